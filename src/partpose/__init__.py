"""partpose: CAD model + camera image -> 6D part pose and robot grasp pose.

Units: millimetres and radians internally (BOP's convention); conversions only at the edges.
Frames are spelled in names: ``cam_from_obj`` maps object-frame points into the camera frame.
"""

__version__ = "0.1.0"
