"""Detect stage: part boxes (+ surface keypoints) from RGB, ``base.Detector``."""
