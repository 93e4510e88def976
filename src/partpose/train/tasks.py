"""What the training loop trains: one small task object per network family, so that one loop (checkpoints,
resume, LR schedule, DDP, dev curve) serves the keypoint-voting network (PVNet) and the dense-correspondence
network (OA-Pose / GDR-Net Patch-PnP). A preset name picks the family: ``lite0`` ... are keypoint presets,
``dense_*`` dense ones."""

from __future__ import annotations

import numpy as np


class KeypointTask:
    family = "keypoint"

    def __init__(self, preset: str, overrides: dict, catalog):
        from partpose.models.pvnet import get_preset

        self.catalog = catalog
        self.mcfg = get_preset(preset).replace(**{k: (tuple(v) if isinstance(v, list) else v)
                                                  for k, v in overrides.items()})
        self.keypoints = {oid: np.asarray(catalog[oid].keypoints, dtype=np.float64) for oid in catalog.obj_ids}

    @staticmethod
    def _config_from_dict(d: dict):
        from partpose.models.pvnet import KeypointNetConfig

        return KeypointNetConfig.from_dict(d)

    def restore(self, state: dict) -> None:
        self.mcfg = self._config_from_dict(state["config"])
        self.keypoints = {int(k): np.asarray(v) for k, v in state["keypoints"].items()}

    def state(self) -> dict:
        return {"config": self.mcfg.to_dict(), "keypoints": {k: v.tolist() for k, v in self.keypoints.items()}}

    def build_model(self, resumed: bool):
        from partpose.models.pvnet import KeypointNet

        return KeypointNet(self.mcfg.replace(pretrained=False) if resumed else self.mcfg, self.catalog.obj_ids)

    def dataset(self, data, split, augment, seed, items):
        from partpose.train.data import KeypointTrainSet

        c = self.mcfg
        return KeypointTrainSet(data, self.catalog.obj_ids, self.keypoints, c.input_scale, c.crop_size, c.out_stride,
                                split=split, augment=augment, seed=seed, items=items)

    def forward(self, model, batch, device):
        import torch

        x = batch["image"].to(device, non_blocking=True).float()
        if device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        return model(x)

    def losses(self, model, out, batch, device, progress: float) -> dict:
        from partpose.models.pvnet import keypoint_losses

        return keypoint_losses(out, batch["labels"].to(device), batch["vectors"].to(device), self.mcfg)

    def export(self, path, model, extra: dict) -> None:
        from partpose.models.pvnet import save_weights

        save_weights(path, model, self.keypoints, extra=extra)

    def estimator(self, model):
        from partpose.estimators.coarse.keypoint import KeypointPoseEstimator

        return KeypointPoseEstimator(model, self.keypoints)


class DenseTask:
    """Dense correspondences (OA-Pose). Dev evaluation detects with the shipped keypoint network's instance masks
    (``detector_weights``) and runs Patch-PnP; ``dense_pnp`` chooses PnP-RANSAC instead."""

    family = "dense"

    def __init__(self, preset: str, overrides: dict, catalog, detector_weights=None, dev_pose: str = "patch"):
        from partpose.models.dense import get_dense_preset, object_table

        self.catalog = catalog
        self.mcfg = get_dense_preset(preset).replace(**{k: (tuple(v) if isinstance(v, list) else v)
                                                        for k, v in overrides.items()})
        self.objects = object_table(catalog, self.mcfg)
        self.detector_weights = detector_weights
        self.dev_pose = dev_pose
        self._detector = None

    def restore(self, state: dict) -> None:
        from partpose.models.dense import DenseNetConfig

        self.mcfg = DenseNetConfig.from_dict(state["config"])

    def state(self) -> dict:
        return {"config": self.mcfg.to_dict(), "keypoints": {}}

    def build_model(self, resumed: bool):
        from partpose.models.dense import DenseCorrNet

        cfg = self.mcfg.replace(pretrained=False) if resumed else self.mcfg
        return DenseCorrNet(cfg, self.catalog.obj_ids, self.objects)

    def dataset(self, data, split, augment, seed, items):
        from partpose.train.dense_data import DenseTrainSet

        return DenseTrainSet(data, self.catalog, self.mcfg, split=split, augment=augment, seed=seed, items=items)

    def forward(self, model, batch, device):
        import torch

        x = batch["image"].to(device, non_blocking=True).float()
        if device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        return model(x, batch["obj_idx"].to(device), batch["box"].to(device), batch["K"].to(device))

    def losses(self, model, out, batch, device, progress: float) -> dict:
        from partpose.models.dense import dense_losses

        b = {k: v.to(device) for k, v in batch.items() if k != "image"}
        return dense_losses(model, out, b, progress)

    def export(self, path, model, extra: dict) -> None:
        from partpose.models.dense import save_dense_weights

        save_dense_weights(path, model, extra=extra)

    def estimator(self, model):
        from partpose.estimators.coarse.dense import DenseConfig, DensePoseEstimator
        from partpose.estimators.coarse.keypoint import KeypointPoseEstimator

        if self._detector is None:
            self._detector = KeypointPoseEstimator.from_weights(self.detector_weights)
        return DensePoseEstimator(model, self._detector, DenseConfig(pose=self.dev_pose))


def make_task(preset: str, overrides: dict, catalog, **kw):
    from partpose.models.dense import DENSE_PRESETS
    from partpose.models.detector import DETECTOR_PRESETS

    if preset in DETECTOR_PRESETS:
        return DetectTask(preset, overrides, catalog)
    if preset in DENSE_PRESETS:
        return DenseTask(preset, overrides, catalog, **kw)
    from partpose.models.pvnet import PRESETS

    if overrides.get("zoom", preset in PRESETS and PRESETS[preset].zoom):  # zoom-in crops (train/zoom_data.py)
        return ZoomKeypointTask(preset, overrides, catalog)
    return KeypointTask(preset, overrides, catalog)


def all_presets() -> list[str]:
    from partpose.models.dense import DENSE_PRESETS
    from partpose.models.detector import DETECTOR_PRESETS
    from partpose.models.pvnet import PRESETS

    return [*PRESETS, *DENSE_PRESETS, *DETECTOR_PRESETS]


class DetectTask(KeypointTask):
    """The keypoint detector (seed 000, ``models/detector.py``): the keypoint task's state, restore and forward
    with its own network, data, losses and export. Dev evaluation: recall of the visible GT boxes (visib_fract >=
    0.1, IoU >= 0.5, top box per part and image) and AP50 on the dev images."""

    family = "detector"

    def __init__(self, preset: str, overrides: dict, catalog, mosaic_p: float = 0.3):
        from partpose.models.detector import get_detector_preset

        self.catalog = catalog
        self.mcfg = get_detector_preset(preset).replace(**{k: (tuple(v) if isinstance(v, list) else v)
                                                           for k, v in overrides.items()})
        self.keypoints = {oid: np.asarray(catalog[oid].keypoints, dtype=np.float64) for oid in catalog.obj_ids}
        self.mcfg = self.mcfg.replace(num_keypoints=len(next(iter(self.keypoints.values()))))
        self.mosaic_p = mosaic_p

    @staticmethod
    def _config_from_dict(d: dict):
        from partpose.models.detector import DetectorConfig

        return DetectorConfig.from_dict(d)

    def build_model(self, resumed: bool):
        from partpose.models.detector import KeypointDetector

        return KeypointDetector(self.mcfg.replace(pretrained=False) if resumed else self.mcfg, self.catalog.obj_ids)

    def dataset(self, data, split, augment, seed, items):
        from partpose.train.detect_data import DetectTrainSet

        return DetectTrainSet(data, self.catalog.obj_ids, self.keypoints, self.mcfg, split=split, augment=augment,
                              seed=seed, items=items, mosaic_p=self.mosaic_p)

    def losses(self, model, out, batch, device, progress: float) -> dict:
        from partpose.models.detector_head import detector_losses

        return detector_losses(out, {k: v.to(device) for k, v in batch.items() if k != "image"}, self.mcfg)

    def export(self, path, model, extra: dict) -> None:
        from partpose.models.detector import save_detector_weights

        save_detector_weights(path, model, {"keypoints": {str(k): v.tolist() for k, v in self.keypoints.items()},
                                            **extra})

    def estimator(self, model):
        from partpose.estimators.detect.detector import KeypointDetectorStage

        return KeypointDetectorStage(model=model, keypoints=self.keypoints)

    def dev_metrics(self, model, dev_data, max_images: int = 0) -> dict:
        """Detection recall / AP50 and the yolo-keypoints ADD(-S) 0.1 d recall on the dev set's targets."""
        from partpose.train.deveval import add_recall, detection_scores, predict_dataset

        est = self.estimator(model)
        det = detection_scores(est, dev_data, max_images=max_images)
        rows, _ = predict_dataset(est, dev_data)
        rec = add_recall(rows, dev_data)
        return {"score": det["recall"], "det_recall": det["recall"], "ap50": det["ap50"],
                "kp_sigma_px": det["kp_sigma_px"], "add01_mean": rec["mean"], "add01_per_object": rec["per_object"],
                "det_per_object": det["per_object"], "proj2d_5px": rec.get("proj2d_5px")}


class ZoomKeypointTask(KeypointTask):
    """The keypoint network on zoom-in crops (``config.zoom``): KeypointTask's network, losses, export and state
    with the zoom-in data. Dev evaluation: ADD(-S) 0.1 d with the shipped part detector's boxes (``score``) and,
    to isolate the network, with the GT visible boxes (``add01_oracle_*``)."""

    family = "keypoint_zoom"

    def dataset(self, data, split, augment, seed, items):
        from partpose.train.zoom_data import ZoomKeypointTrainSet

        return ZoomKeypointTrainSet(data, self.catalog.obj_ids, self.keypoints, self.mcfg, split=split,
                                    augment=augment, seed=seed, items=items)

    def estimator(self, model):
        from partpose.estimators.coarse.keypoint_zoom import ZoomKeypointEstimator
        from partpose.estimators.detect.detector import KeypointDetectorStage

        if getattr(self, "_detector", None) is None:
            self._detector = KeypointDetectorStage()  # the shipped part detector, loaded once
        return ZoomKeypointEstimator(model, self.keypoints, self._detector)

    def dev_metrics(self, model, dev_data, max_images: int = 0) -> dict:
        from partpose.train.deveval import add_recall, gt_detections, predict_dataset

        est = self.estimator(model)
        rows, _ = predict_dataset(est, dev_data)
        rec = add_recall(rows, dev_data)
        rows_o, _ = predict_dataset(est, dev_data, detections=gt_detections)
        orc = add_recall(rows_o, dev_data)
        return {"score": rec["mean"], "add01_mean": rec["mean"], "add01_per_object": rec["per_object"],
                "det_per_object": rec["per_object"], "n_targets": rec["n_targets"],
                **{k: rec[k] for k in ("add_0.3d", "proj2d_5px", "proj2d_20px", "detected") if k in rec},
                "add01_oracle_mean": orc["mean"], "add01_oracle_per_object": orc["per_object"],
                "proj2d_5px_oracle": orc.get("proj2d_5px")}
