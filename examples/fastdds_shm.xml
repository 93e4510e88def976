<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for partpose ros2 and a camera driver on the same machine: shared-memory transport (16 MB
     segments) first, UDP with 4 MB socket buffers second. With the default transport of the ROS 2 wheels a
     640x480 RGB image (0.9 MB) travels in UDP fragments: best-effort readers lose about half of them and
     reliable ones wait for the 3 s heartbeat to get a lost fragment again (docs/ros2.md).
     Use: export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/examples/fastdds_shm.xml (in every process). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_transport</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_transport</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="partpose_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_transport</transport_id>
        <transport_id>udp_transport</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
