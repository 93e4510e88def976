"""The one dataset runner: any ``PoseEstimator`` (a preset pipeline or a bare estimator) over a BOP dataset ->
BOP results rows. Used by ``partpose predict --dataset``, the training dev curve and the benchmarks."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation


def dataset_catalog(ds, models_dir=None):
    """The dataset's models (``models_dir`` or ``DATASET/models``) as a ``Catalog``."""
    from partpose.data.catalog import Catalog

    return Catalog.from_dir(models_dir if models_dir is not None else ds.models_dir)


def dataset_observation(ds, scene_id: int, im_id: int) -> Observation:
    """RGB (when the file exists) and depth (when ``ds.has_depth``) of one image, with its camera."""
    rgb = ds.rgb(scene_id, im_id) if ds.image_path(scene_id, im_id, "rgb").exists() else None
    depth = ds.depth(scene_id, im_id) if ds.has_depth(scene_id, im_id) else None
    return Observation(rgb, ds.camera(scene_id, im_id), depth)


def predict_dataset(estimator, dataset_dir, split: str = "test", targets_only: bool = True,
                    detections: Callable[..., list[Detection2D]] | None = None,
                    progress: Callable[[int, int], None] | None = None, catalog=None, needs_depth: bool = False):
    """Run ``estimator`` on every image of the BOP targets -> (``PoseResult`` rows, best first per image; one
    timings dict per image, seconds, with ``"image"`` the wall time of the call).

    Each image's observation carries depth when the dataset has it. The catalog passed to the estimator is the
    dataset's (``catalog`` or ``DATASET/models``) restricted, with ``targets_only``, to the image's target objects
    (``Catalog.subset``; rows of other objects are dropped as well). ``detections``: optional ``f(dataset,
    scene_id, im_id) -> list[Detection2D]`` given to the estimator (oracle boxes in ablations). ``needs_depth``: skip images without a
    depth file (an ``InputError`` when none has one). ``progress(done, total)`` after each image."""
    from partpose.data.bop import BopDataset
    from partpose.data.results import PoseResult

    ds = BopDataset(dataset_dir, split)
    cat = catalog if catalog is not None else dataset_catalog(ds)
    wanted: dict[tuple[int, int], set[int]] = {}
    for t in ds.targets():
        wanted.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
    images = sorted(wanted)
    if needs_depth:
        images = [k for k in images if ds.has_depth(*k)]
        if not images:
            raise InputError(f"{dataset_dir}: no target image has a depth file")
    rows, times = [], []
    for n, (sid, im) in enumerate(images):
        obs = dataset_observation(ds, sid, im)
        sub = cat.subset(wanted[(sid, im)]) if targets_only else cat
        dets = None if detections is None else detections(ds, sid, im)
        t0 = time.perf_counter()
        est = estimator.estimate(obs, sub, dets)
        dt = time.perf_counter() - t0
        times.append({**est.timings, "image": dt})
        for i in np.argsort(-np.asarray(est.scores, dtype=np.float64), kind="stable") if len(est) else []:
            oid = est.obj_ids[i]
            if targets_only and oid not in wanted[(sid, im)]:
                continue
            rows.append(PoseResult(sid, im, oid, float(est.scores[i]), est.poses[i], dt))
        if progress is not None:
            progress(n + 1, len(images))
    return rows, times
