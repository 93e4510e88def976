"""``partpose predict --method registration`` glue (kept until the generic dataset runner and the preset-based
``predict`` replace it): a BOP dataset -> results CSV, or one depth frame -> PoseEstimates."""

from __future__ import annotations

import numpy as np

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.estimators.registration.estimator import RegistrationConfig, RegistrationEstimator
from partpose.estimators.registration.masked import mask_detections


def predict_dataset(dataset_dir, out_csv, split: str = "test", config: RegistrationConfig = RegistrationConfig(),
                    log=print) -> int:
    """``partpose predict --method registration --dataset DIR --out results.csv``: every target image that has a
    depth file, mask-free (objects from the BOP targets), BOP results CSV written atomically. Returns rows."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.results import write_results_csv

    ds = BopDataset(dataset_dir, split)
    est = RegistrationEstimator(Catalog.from_dir(ds.models_dir), config)
    by_image: dict = {}
    for t in ds.targets():
        by_image.setdefault((t.scene_id, t.im_id), []).append(t.obj_id)
    rows = []
    for (sid, im), oids in sorted(by_image.items()):
        if not ds.has_depth(sid, im):
            continue
        rgb = ds.rgb(sid, im) if ds.image_path(sid, im, "rgb").exists() else None
        obs = Observation(rgb, ds.camera(sid, im), ds.depth(sid, im))
        res = est.estimate(obs, detections=_whole_image(obs, sorted(set(oids))))
        rows += res.to_results(sid, im, res.timings["total"])
        log(f"scene {sid} image {im}: {len(res)} poses in {res.timings['total']:.1f} s")
    if not rows:
        raise InputError(f"{dataset_dir}: no target image has a depth file")
    write_results_csv(out_csv, rows)
    return len(rows)


def predict_frame(depth_path, camera_path, models_dir, obj_ids=None, rgb_path=None, mask_path=None,
                  depth_scale: float | None = None, config: RegistrationConfig = RegistrationConfig()) -> PoseEstimates:
    """``--image RGB --depth DEPTH --camera CAM.json`` for one frame; ``mask_path`` (optional): a label image
    whose non-zero values are instances (one object id in ``obj_ids`` per label, in sorted label order)."""
    from partpose.data.catalog import Catalog
    from partpose.data.io import read_image

    obs = Observation.from_files(camera_path, rgb_path, depth_path, depth_scale)
    est = RegistrationEstimator(Catalog.from_dir(models_dir), config)
    if mask_path is None:
        return est.estimate(obs, detections=None if obj_ids is None else _whole_image(obs, obj_ids))
    lab = read_image(mask_path, "unchanged")
    lab = lab[..., 0] if lab.ndim == 3 else lab
    labels = [v for v in np.unique(lab) if v != 0]
    if not labels:
        raise InputError(f"{mask_path}: mask image is empty")
    if obj_ids is None or len(obj_ids) != len(labels):
        raise InputError(f"{mask_path}: {len(labels)} mask labels need as many obj_ids, got {obj_ids}")
    return est.estimate(obs, detections=mask_detections([lab == v for v in labels], obj_ids))


def _whole_image(obs: Observation, obj_ids) -> list[Detection2D]:
    """Mask-free "detections" of ``obj_ids`` covering the whole image."""
    return [Detection2D(int(o), (0.0, 0.0, obs.camera.width, obs.camera.height)) for o in obj_ids]
