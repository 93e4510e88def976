"""One pipeline for every method: detect -> coarse pose -> refine -> verify, itself a ``base.PoseEstimator``, and
the working-range gate every pipeline ends with.

Every stage is a small strategy object with its own frozen config, written against the protocols of
``partpose.estimators.base`` (``Detector``, ``PoseEstimator``, ``Refiner``, ``Verifier``); the pipeline only chains
them and times them. The named presets (``make_pipeline("rgbd-registration", catalog)``) are in
``partpose.estimators.presets``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.estimators.base import (
    Detection2D,
    Detector,
    Observation,
    PoseEstimates,
    PoseEstimator,
    PoseHypothesis,
    Refiner,
    Verifier,
)

#: Stage timings every pipeline reports in ``PoseEstimates.timings`` (seconds; 0.0 for an absent stage). The coarse
#: stage's own timings follow as ``coarse.<name>``.
STAGES = ("detect", "coarse", "refine", "verify", "total")


@dataclass(frozen=True)
class WorkingRange:
    """The last gate of every pipeline, verified or not: a pose whose object centre is nearer than ``min_depth_mm``
    or farther than ``max_depth_mm`` from the camera (along its optical axis), or whose bounding sphere (the model's
    box centre, radius half the diameter) projects entirely outside the image, is never returned; it moves to
    ``PoseEstimates.dropped`` with ``extras['reason']``. A network's pose 177 m away is not an answer, confident or
    not."""

    min_depth_mm: float = 100.0
    max_depth_mm: float = 3000.0

    def __post_init__(self):
        if not (0 <= self.min_depth_mm < self.max_depth_mm):
            raise InputError(f"working range: need 0 <= min < max depth, got {self.min_depth_mm:g}-"
                             f"{self.max_depth_mm:g} mm")

    def reason(self, observation: Observation, catalog, obj_id: int, cam_from_obj) -> str | None:
        """Why ``cam_from_obj`` (mm) of ``obj_id`` cannot be returned, or None."""
        centre_obj, radius = np.zeros(3), 0.0
        if catalog is not None and obj_id in catalog:
            m = catalog[obj_id]
            centre_obj = m.bbox_corners.mean(axis=0)
            radius = 0.5 * m.diameter
        c = cam_from_obj.R @ centre_obj + cam_from_obj.t
        if not np.all(np.isfinite(c)):
            return "pose is not finite"
        if not (self.min_depth_mm <= c[2] <= self.max_depth_mm):
            return (f"distance {c[2]:.0f} mm outside the working range {self.min_depth_mm:g}-{self.max_depth_mm:g} "
                    "mm")
        cam = observation.camera
        uv = cam.K[:2, :2] @ (c[:2] / c[2]) + cam.K[:2, 2]
        r_px = float(max(cam.K[0, 0], cam.K[1, 1])) * radius / c[2]
        if (uv[0] + r_px < 0 or uv[1] + r_px < 0 or uv[0] - r_px > cam.width or uv[1] - r_px > cam.height):
            return f"projection misses the image (centre at {uv[0]:.0f}, {uv[1]:.0f} px)"
        return None

    def apply(self, observation: Observation, catalog, estimates: PoseEstimates) -> PoseEstimates:
        """``estimates`` without the poses that fail :meth:`reason` (those appended to ``dropped``)."""
        keep = []
        for i, (oid, pose, score, extras) in enumerate(estimates):
            why = self.reason(observation, catalog, oid, pose)
            if why is None:
                keep.append(i)
            else:
                estimates.dropped.append(PoseHypothesis(oid, pose, float(score), "working-range",
                                                        {**extras, "reason": why}))
        return estimates if len(keep) == len(estimates) else estimates.select(keep)


class Pipeline:
    """``detector`` (optional: without it the coarse stage finds its own objects) -> ``coarse`` -> each of
    ``refiners`` -> ``verifier`` (optional) -> ``working_range`` (:class:`WorkingRange`; None switches it off).
    ``estimate`` follows the ``PoseEstimator`` protocol; detections passed to it replace the detector's. Each
    estimate keeps the ``extras['source']`` of the stage that made it."""

    def __init__(self, coarse: PoseEstimator, detector: Detector | None = None, refiners: Sequence[Refiner] = (),
                 verifier: Verifier | None = None, name: str = "pipeline",
                 working_range: WorkingRange | None = WorkingRange()):
        for what, obj, proto in (("coarse", coarse, PoseEstimator), ("detector", detector, Detector),
                                 ("verifier", verifier, Verifier), *(("refiner", r, Refiner) for r in refiners)):
            if obj is not None and not isinstance(obj, proto):
                raise TypeError(f"pipeline {name}: {what} {type(obj).__name__} does not follow base.{proto.__name__}")
        self.coarse = coarse
        self.detector = detector
        self.refiners = tuple(refiners)
        self.verifier = verifier
        self.name = name
        self.working_range = working_range

    @property
    def min_score(self) -> float:
        """The confidence below which a pose is not confident: the verifier's threshold (0 without a verifier)."""
        return float(getattr(self.verifier, "threshold", 0.0)) if self.verifier is not None else 0.0

    def __repr__(self) -> str:
        parts = [type(s).__name__ for s in (self.detector, self.coarse, *self.refiners, self.verifier) if s is not None]
        return f"Pipeline({self.name}: {' -> '.join(parts)})"

    def prepare(self, catalog=None) -> float:
        """The model-side work of every stage that has it (an optional ``prepare(catalog)``: tables, viewpoint
        models, compiled loops), done now -- at a service's start -- instead of in the first estimate. Seconds."""
        t0 = time.perf_counter()
        for stage in (self.detector, self.coarse, *self.refiners, self.verifier):
            if stage is not None and hasattr(stage, "prepare"):
                stage.prepare(catalog)
        return time.perf_counter() - t0

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        t = {k: 0.0 for k in STAGES}
        t0 = time.perf_counter()
        if detections is None and self.detector is not None:
            detections = self.detector.detect(observation, catalog)
        t1 = time.perf_counter()
        t["detect"] = t1 - t0
        est = self.coarse.estimate(observation, catalog, detections)
        t2 = time.perf_counter()
        t["coarse"] = t2 - t1
        inner = {f"coarse.{k}": float(v) for k, v in est.timings.items()}
        for r in self.refiners:
            est = r.refine(observation, catalog, est)
        t3 = time.perf_counter()
        t["refine"] = t3 - t2
        if self.verifier is not None:
            est = self.verifier.verify(observation, catalog, est)
        if self.working_range is not None:
            est = self.working_range.apply(observation, catalog, est)
        t4 = time.perf_counter()
        t["verify"] = t4 - t3
        t["total"] = t4 - t0
        est.timings = {**t, **inner}
        return est
