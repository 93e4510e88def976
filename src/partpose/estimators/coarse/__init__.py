"""Coarse-pose stages (``base.PoseEstimator``): keypoint voting, zoom-in keypoints, dense correspondences, template
search (RGB) and CAD-to-depth registration (``registration/``)."""
