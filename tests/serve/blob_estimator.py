"""A small real estimator for testing the HTTP layer before/without trained weights (not a mock: it computes a
pose from the image). It finds the largest saturated colour blob, back-projects its centroid at the median
depth under it (when depth is sent) or at the distance where the first catalog part's diameter spans the blob,
and returns that translation with the identity rotation and the blob's area fraction as score."""

from __future__ import annotations

import numpy as np

from partpose.estimators.base import PoseEstimates
from partpose.geometry.pose import Pose


class BlobEstimator:
    name = "blob-test"

    def __init__(self, catalog=None, sleep_s: float = 0.0):
        self.sleep_s = sleep_s
        self.calls = 0

    def estimate(self, observation, catalog, detections=None) -> PoseEstimates:
        import time

        import cv2

        self.calls += 1
        rgb = observation.image
        small = cv2.resize(rgb, (rgb.shape[1] // 4, rgb.shape[0] // 4), interpolation=cv2.INTER_AREA)
        hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV)
        mask = ((hsv[..., 1] > 90) & (hsv[..., 2] > 40)).astype(np.uint8)
        n, lab, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if self.sleep_s:
            time.sleep(self.sleep_s)
        if n <= 1:
            return PoseEstimates()
        i = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        u, v = (cents[i] * 4 + 1.5)  # back to full-resolution pixel centres
        cam = observation.camera
        oid = catalog.obj_ids[0]
        if observation.depth is not None:
            big = cv2.resize((lab == i).astype(np.uint8), (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
            z_vals = observation.depth[(big > 0) & (observation.depth > 0)]
            z = float(np.median(z_vals)) if z_vals.size else 1000.0
        else:
            extent = 4.0 * max(stats[i, cv2.CC_STAT_WIDTH], stats[i, cv2.CC_STAT_HEIGHT])
            z = cam.fx * catalog.info(oid)["diameter"] / max(extent, 1.0)
        t = np.array([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z])
        score = float(stats[i, cv2.CC_STAT_AREA]) / mask.size
        out = PoseEstimates()
        out.append(oid, Pose(np.eye(3), t), score, {"source": "blob"})
        return out
