"""Pose estimators: ``estimate(observation, catalog) -> PoseEstimates``."""

from partpose.estimators.base import Observation, PoseEstimates

__all__ = ["Observation", "PoseEstimates"]
