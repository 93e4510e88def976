"""``RegistrationEstimator``: CAD model -> depth registration behind the ``base.PoseEstimator`` protocol.

Detections with masks go to the masked pipeline (``masked.MaskedPipeline``: Shape-NMS, FPFH-RANSAC + view
selection, ICP); without detections, or for detections without masks, the mask-free pipeline
(``maskfree.MaskFreePipeline``: table removal, PPF voting, ICP) searches one instance per object.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.estimators.coarse.registration.masked import MaskedConfig, MaskedPipeline
from partpose.estimators.coarse.registration.maskfree import MaskFreeConfig, MaskFreePipeline
from partpose.estimators.coarse.registration.models import ModelConfig, ModelStore
from partpose.estimators.common.depth import CloudConfig


@dataclass(frozen=True)
class RegistrationConfig:
    """The whole depth-based estimator."""

    model: ModelConfig = ModelConfig()  # surface samples, voxel, scoring meshes, ICP refinement
    cloud: CloudConfig = CloudConfig()  # depth back-projection
    masked: MaskedConfig = MaskedConfig()  # detections with masks
    maskfree: MaskFreeConfig = MaskFreeConfig()  # no masks: table scenes, one instance per object


class RegistrationEstimator:
    """CAD-model-to-depth registration. Caches per-model data (point sets, PPF tables, view templates) for the
    catalog it last saw; pass the same catalog object to keep them."""

    def __init__(self, catalog=None, config: RegistrationConfig = RegistrationConfig()):
        self.config = config
        self._bind(catalog)

    def _bind(self, catalog) -> None:
        self.catalog = catalog
        self.models = ModelStore(catalog, self.config.model)
        self.masked = MaskedPipeline(self.models, self.config.masked, self.config.cloud)
        self.maskfree = MaskFreePipeline(self.models, self.config.maskfree, self.config.cloud)

    @property
    def renderer(self):
        """The ray caster holding the catalog's (decimated) meshes, keyed by obj_id."""
        return self.models.renderer

    def estimate(self, observation: Observation, catalog=None, detections: list[Detection2D] | None = None) -> PoseEstimates:
        """Every pose found in ``observation`` (needs depth; RGB adds the mask-free colour term).

        ``catalog``: the objects searched. None: the one given at construction; one whose obj_ids are all in it
        (a subset, e.g. a frame's targets): only those, with the per-model caches kept; any other catalog replaces
        it (and its caches). ``detections``: None -> mask-free search of every object searched, one instance each;
        detections with ``mask`` -> Shape-NMS per object, then one masked registration per kept mask (the
        detection's score orders the NMS and is kept in ``extras['detection_score']``); detections without a mask
        -> mask-free search of their obj_ids (boxes are not used); an empty list -> no estimates. A detection of an
        object not searched is an InputError. Every estimate has ``extras`` ``source`` ("registration"), ``mode``
        ("masked" / "maskfree"), ``hypothesis`` (the generator that won: ransac, view, flip, ppf), ``fit``,
        ``coverage``, ``time`` (s)."""
        t0 = time.perf_counter()
        if not isinstance(observation, Observation):
            raise InputError(f"the registration estimator takes an Observation, got {type(observation).__name__}")
        observation.require_depth("the registration estimator")
        ids = self._searched(catalog)
        out = PoseEstimates()
        if detections is None:
            out.extend(self.maskfree.estimate(observation, ids))
        else:
            for d in detections:
                if d.obj_id not in ids:
                    raise InputError(f"detection of unknown obj_id {d.obj_id}; the catalog has {ids}")
            with_mask = [d for d in detections if d.mask is not None]
            if with_mask:
                out.extend(self.masked.estimate(observation, with_mask))
            out.extend(self.maskfree.estimate(observation, sorted({d.obj_id for d in detections if d.mask is None})))
        _number_groups(out)
        out.timings["total"] = time.perf_counter() - t0
        return out

    def prepare(self, catalog=None) -> None:
        """Everything the mask-free search of ``catalog`` (as in ``estimate``) needs per part -- surface samples,
        point sets, the ray caster's meshes, PPF tables, colour samples -- and the compiled loops loaded, so that the
        first frame pays none of it."""
        from partpose.estimators.coarse.registration.projective import compile_kernels

        compile_kernels()
        for oid in self._searched(catalog):
            self.models.get(oid)
            self.maskfree.ppf_model(oid)
            self.maskfree.colour.samples(self.models.catalog[oid])

    def _searched(self, catalog) -> list[int]:
        """The obj_ids searched with ``catalog`` (see ``estimate``), rebinding to it unless it is a subset."""
        if catalog is not None and catalog is not self.catalog:
            ids = [int(o) for o in catalog.obj_ids]
            if self.catalog is None or not all(o in self.catalog for o in ids):
                self._bind(catalog)
            return ids
        if self.catalog is None:
            raise InputError("the registration estimator needs a catalog (at construction or in estimate)")
        return [int(o) for o in self.catalog.obj_ids]


def _number_groups(est: PoseEstimates) -> None:
    """With multi-hypothesis output (``maskfree.hypotheses`` > 1) every estimate gets a unique ``extras['group']``
    shared only by the hypotheses of one object (the refine and verify stages keep the best of each group); the
    mask-free pipeline numbers its groups per call, the masked estimates have none."""
    if not any("group" in ex for ex in est.extras):
        return
    new: dict = {}
    for i, ex in enumerate(est.extras):
        key = ("g", ex["group"]) if "group" in ex else ("i", i)
        ex["group"] = new.setdefault(key, len(new))
