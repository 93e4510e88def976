"""What flows between pipeline stages, and the stage interfaces.

Every stage (detector, coarse estimator, refiner, verifier) imports this module and never another stage; the
pipeline that chains them (``partpose.estimators.pipeline``) sits above them all.

- ``Observation``: one camera frame (RGB and/or depth in mm, camera).
- ``Detection2D``: a 2D detection (obj_id, box ``xywh`` px, score, optional mask).
- ``PoseHypothesis``: one pose candidate (obj_id, ``cam_from_obj`` mm, score, source, extras).
- ``PoseEstimates``: the estimates of one frame, what every estimator returns.
- ``PoseEstimator`` / ``Detector`` / ``Refiner`` / ``Verifier``: the stage protocols.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose


@dataclass(frozen=True, eq=False)
class Observation:
    """One camera frame. ``image``: (H, W, 3) uint8 RGB or None; ``depth``: (H, W) mm or None (0 = no
    measurement); at least one of them; both match the ``camera``'s size. Depth is validated (finite, >= 0, not
    all zero) and stored as float32."""

    image: np.ndarray | None
    camera: Camera
    depth: np.ndarray | None = None

    def __post_init__(self):
        from partpose.errors import InputError

        if self.image is None and self.depth is None:
            raise InputError("an observation needs an RGB image, a depth image or both")
        if self.image is not None:
            im = np.asarray(self.image)
            if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
                raise InputError(f"image must be (H, W, 3) uint8 RGB, got {im.shape} {im.dtype}")
            if (im.shape[1], im.shape[0]) != (self.camera.width, self.camera.height):
                raise InputError(f"image is {im.shape[1]}x{im.shape[0]} but the camera is "
                                 f"{self.camera.width}x{self.camera.height}")
        if self.depth is not None:
            from partpose.estimators.common.depth import check_depth

            object.__setattr__(self, "depth", check_depth(self.depth, self.camera, name="depth image"))

    @property
    def has_depth(self) -> bool:
        return self.depth is not None

    @property
    def has_rgb(self) -> bool:
        return self.image is not None

    def require_rgb(self, who: str) -> np.ndarray:
        """The RGB image, or an InputError saying that ``who`` needs one."""
        from partpose.errors import InputError

        if self.image is None:
            raise InputError(f"{who} needs an RGB image: the observation has depth only")
        return self.image

    def require_depth(self, who: str) -> np.ndarray:
        """The depth image (mm), or an InputError saying that ``who`` needs one."""
        from partpose.errors import InputError

        if self.depth is None:
            raise InputError(f"{who} needs depth: the observation has none (give --depth or a dataset with depth)")
        return self.depth

    @classmethod
    def from_files(cls, camera_path, image_path=None, depth_path=None, depth_scale: float | None = None) -> Observation:
        """Camera JSON + RGB and/or depth PNG (``depth_scale`` from the argument, else the JSON, else 1.0)."""
        from pathlib import Path

        from partpose.data.io import read_image, read_json
        from partpose.estimators.common.depth import read_depth_image

        camera = Camera.from_json(camera_path)
        depth = None
        if depth_path is not None:
            if depth_scale is None:
                depth_scale = float(read_json(camera_path).get("depth_scale", 1.0))
            depth = read_depth_image(Path(depth_path), depth_scale, camera)
        image = read_image(image_path, "color") if image_path is not None else None
        return cls(image, camera, depth)


@dataclass(frozen=True, eq=False)
class Detection2D:
    """A 2D detection: ``box_xywh`` (x, y, w, h) in full-resolution pixels (BOP ``bbox`` convention), ``score`` in
    [0, 1], optional ``mask`` (H, W) bool of the image's size; ``extras`` detector details."""

    obj_id: int
    box_xywh: tuple[float, float, float, float]
    score: float = 1.0
    mask: np.ndarray | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        from partpose.errors import InputError

        b = tuple(float(v) for v in self.box_xywh)
        if len(b) != 4 or not all(np.isfinite(b)) or b[2] < 0 or b[3] < 0:
            raise InputError(f"detection of obj {self.obj_id}: box must be (x, y, w, h) with w, h >= 0, got {b}")
        object.__setattr__(self, "box_xywh", b)
        object.__setattr__(self, "obj_id", int(self.obj_id))
        object.__setattr__(self, "score", float(self.score))

    @property
    def box_xyxy(self) -> tuple[float, float, float, float]:
        x, y, w, h = self.box_xywh
        return (x, y, x + w, y + h)

    @classmethod
    def from_xyxy(cls, obj_id: int, box_xyxy, score: float = 1.0, mask=None, **extras) -> Detection2D:
        x0, y0, x1, y1 = (float(v) for v in box_xyxy)
        return cls(obj_id, (x0, y0, x1 - x0, y1 - y0), score, mask, dict(extras))


@dataclass(eq=False)
class PoseHypothesis:
    """One pose candidate of ``obj_id``: ``cam_from_obj`` (mm), ``score`` in [0, 1], the ``source`` stage/method
    that made it, ``extras`` (keypoints, residuals, verifier terms, why it was dropped)."""

    obj_id: int
    cam_from_obj: Pose
    score: float = 0.0
    source: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass
class PoseEstimates:
    """Parallel lists: ``poses[i]`` (cam_from_obj, mm) of ``obj_ids[i]`` with ``scores[i]`` in [0, 1]; ``extras[i]``
    holds method details (keypoints, covariances, inlier ratios); ``timings`` seconds per stage; ``dropped``: the
    hypotheses a stage refused (outside the image, outside the working range, empty contour), each with
    ``extras['reason']`` -- kept for reports, never returned as poses."""

    poses: list[Pose] = field(default_factory=list)
    obj_ids: list[int] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    extras: list[dict] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    dropped: list[PoseHypothesis] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self):
        """Yield ``(obj_id, cam_from_obj, score, extras)`` per estimate."""
        return iter(zip(self.obj_ids, self.poses, self.scores, self.extras))

    def append(self, obj_id: int, cam_from_obj: Pose, score: float, extras: dict | None = None) -> None:
        self.obj_ids.append(int(obj_id))
        self.poses.append(cam_from_obj)
        self.scores.append(float(score))
        self.extras.append(dict(extras or {}))

    def extend(self, other: PoseEstimates) -> None:
        """Append ``other``'s estimates; its timings are added to ours per key."""
        self.obj_ids += other.obj_ids
        self.poses += other.poses
        self.scores += other.scores
        self.extras += other.extras
        for k, v in other.timings.items():
            self.timings[k] = self.timings.get(k, 0.0) + v
        self.dropped += other.dropped

    def select(self, indices) -> PoseEstimates:
        """A new PoseEstimates with the estimates at ``indices`` (in that order), same timings."""
        idx = [int(i) for i in indices]
        return PoseEstimates([self.poses[i] for i in idx], [self.obj_ids[i] for i in idx],
                             [self.scores[i] for i in idx], [self.extras[i] for i in idx], dict(self.timings),
                             list(self.dropped))

    def filter(self, min_score: float) -> PoseEstimates:
        """The estimates scoring at least ``min_score``."""
        return self.select(i for i, s in enumerate(self.scores) if s >= min_score)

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


# ------------------------------------------------------------------------------------------------- stage protocols
@runtime_checkable
class PoseEstimator(Protocol):
    """A coarse pose stage (or a whole pipeline): every pose it finds in one frame. ``catalog`` restricts and
    describes the objects; ``detections`` (optional) replace the estimator's own detection."""

    def estimate(self, observation: Observation, catalog, detections: list[Detection2D] | None = None) -> PoseEstimates: ...


@runtime_checkable
class Detector(Protocol):
    """A detection stage: 2D boxes (and masks) of the catalog's objects in one frame."""

    def detect(self, observation: Observation, catalog) -> list[Detection2D]: ...


@runtime_checkable
class Refiner(Protocol):
    """A refinement stage: each estimate's pose made more precise (may add hypotheses, never drops silently:
    a dropped estimate leaves a reason in the returned extras or is removed with ``extras['dropped']``)."""

    def refine(self, observation: Observation, catalog, estimates: PoseEstimates) -> PoseEstimates: ...


@runtime_checkable
class Verifier(Protocol):
    """A verification stage: sets each estimate's score to a calibrated confidence in [0, 1] (terms in
    ``extras['verify']``) and drops poses that cannot be right (outside the image or the working range)."""

    def verify(self, observation: Observation, catalog, estimates: PoseEstimates) -> PoseEstimates: ...
