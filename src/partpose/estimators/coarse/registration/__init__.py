"""Depth-based pose estimation by CAD-model registration ("CAD-guided 6D pose estimation with deep learning in
digital twin for industrial collaborative robot manipulation": Shape-NMS, view selection, CAD-to-point-cloud
registration; mask-free search by point-pair features). See docs/registration.md.

Modules: ``points`` (point sets), ``strategies`` (FPFH-RANSAC, ICP), ``scoring`` (depth/colour agreement),
``views`` (view selection), ``models`` (per-model data, visible points, ICP rounds), ``masked`` / ``maskfree``
(the two pipelines), ``ppf`` (point-pair-feature voting), ``segments`` (RGB-D edge segments: the mask-free
search's second hypothesis source), ``estimator`` (``RegistrationEstimator``). Datasets run
through ``partpose.estimators.runner.predict_dataset`` as every estimator does.
"""

from partpose.estimators.coarse.registration.estimator import RegistrationConfig, RegistrationEstimator
from partpose.estimators.coarse.registration.masked import MaskedConfig, MaskedPipeline, mask_detections, shape_nms
from partpose.estimators.coarse.registration.maskfree import MaskFreeConfig, MaskFreePipeline
from partpose.estimators.coarse.registration.models import ModelConfig, ModelStore
from partpose.estimators.coarse.registration.points import FeatureConfig, PointSet, make_point_set, subset
from partpose.estimators.coarse.registration.ppf import PpfConfig
from partpose.estimators.coarse.registration.scoring import DepthScore, DepthScoreConfig, DepthScorer, masked_confidence
from partpose.estimators.coarse.registration.segments import SegmentConfig
from partpose.estimators.coarse.registration.strategies import (
    FpfhRansac,
    FpfhRansacConfig,
    Icp,
    IcpConfig,
    RegistrationResult,
)
from partpose.estimators.coarse.registration.views import NormalMapDescriptor, ViewSelectionConfig, ViewSelector

__all__ = [
    "DepthScore", "DepthScoreConfig", "DepthScorer", "FeatureConfig", "FpfhRansac", "FpfhRansacConfig", "Icp",
    "IcpConfig", "MaskFreeConfig", "MaskFreePipeline", "MaskedConfig", "MaskedPipeline", "ModelConfig",
    "ModelStore", "NormalMapDescriptor", "PointSet", "PpfConfig", "RegistrationConfig", "RegistrationEstimator",
    "RegistrationResult", "SegmentConfig", "ViewSelectionConfig", "ViewSelector", "make_point_set", "mask_detections",
    "masked_confidence", "shape_nms", "subset",
]
