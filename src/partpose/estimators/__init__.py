"""Pose estimators: stages behind the protocols of ``base`` (``estimate(observation, catalog, detections=None) ->
PoseEstimates``), chained by ``pipeline.Pipeline`` and named by presets (``pipeline.make_pipeline``,
``pipeline.list_presets``); ``runner.predict_dataset`` runs any of them over a BOP dataset."""

from partpose.estimators.base import Detection2D, Observation, PoseEstimates, PoseEstimator, PoseHypothesis

__all__ = ["Detection2D", "Observation", "PoseEstimates", "PoseEstimator", "PoseHypothesis"]
