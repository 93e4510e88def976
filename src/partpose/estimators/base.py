"""The estimator interface: ``estimate(observation, catalog) -> PoseEstimates``."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose


@dataclass(frozen=True, eq=False)
class Observation:
    """One camera image. ``image``: (H, W, 3) uint8 RGB; ``camera`` matches its size; ``depth`` (mm) optional."""

    image: np.ndarray
    camera: Camera
    depth: np.ndarray | None = None

    def __post_init__(self):
        from partpose.errors import InputError

        im = np.asarray(self.image)
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise InputError(f"image must be (H, W, 3) uint8 RGB, got {im.shape} {im.dtype}")
        if (im.shape[1], im.shape[0]) != (self.camera.width, self.camera.height):
            raise InputError(f"image is {im.shape[1]}x{im.shape[0]} but the camera is "
                             f"{self.camera.width}x{self.camera.height}")


@dataclass
class PoseEstimates:
    """Parallel lists: ``poses[i]`` (cam_from_obj, mm) of ``obj_ids[i]`` with ``scores[i]`` in [0, 1]; ``extras[i]``
    holds method details (keypoints, covariances, inlier ratios); ``timings`` seconds per stage."""

    poses: list[Pose] = field(default_factory=list)
    obj_ids: list[int] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    extras: list[dict] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self):
        """Yield ``(obj_id, cam_from_obj, score, extras)`` per estimate."""
        return iter(zip(self.obj_ids, self.poses, self.scores, self.extras))

    def best(self, obj_id: int) -> tuple[Pose, float] | None:
        """Highest-scoring (pose, score) of ``obj_id`` or None."""
        i = self.best_per_object().get(int(obj_id))
        return None if i is None else (self.poses[i], self.scores[i])

    def to_results(self, scene_id: int, im_id: int, time: float = -1.0):
        """-> BOP results rows (``partpose.data.results.PoseResult``), highest score first."""
        from partpose.data.results import PoseResult

        order = sorted(range(len(self)), key=lambda i: -self.scores[i])
        return [PoseResult(scene_id, im_id, self.obj_ids[i], float(self.scores[i]), self.poses[i], time) for i in order]

    def best_per_object(self) -> dict[int, int]:
        """obj_id -> index of its highest-scoring estimate."""
        best: dict[int, int] = {}
        for i, (o, s) in enumerate(zip(self.obj_ids, self.scores)):
            if o not in best or s > self.scores[best[o]]:
                best[o] = i
        return best
