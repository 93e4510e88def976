"""Pose estimators by stage: ``detect/`` -> ``coarse/`` -> ``refine/`` -> ``verify/`` (maths shared by stages in
``common/``), each behind the protocols of ``base`` (``estimate(observation, catalog, detections=None) ->
PoseEstimates``), chained by ``pipeline.Pipeline`` and named by ``presets`` (``presets.make_pipeline``,
``presets.list_presets``); ``runner.predict_dataset`` runs any of them over a BOP dataset."""

from partpose.estimators.base import Detection2D, Observation, PoseEstimates, PoseEstimator, PoseHypothesis

__all__ = ["Detection2D", "Observation", "PoseEstimates", "PoseEstimator", "PoseHypothesis"]
