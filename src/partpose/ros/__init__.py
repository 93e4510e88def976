"""partpose on a ROS 2 graph: message conversion (``messages``, pure Python through ``rosbags``), frame
synchronisation (``sync``), the output messages of one frame (``outputs``), the rclpy node (``node``, needs the
ROS 2 wheels of ``scripts/setup.sh --ros``) and bag processing (``bag``). Nothing here imports rclpy at import
time except ``node``, which only ``partpose ros2`` imports."""
