"""``partpose detect``: 2D part detections (boxes + surface keypoints) from the part detector.

``--dataset DIR --out detections.json``: every target image of the split (all images without a targets file) ->
BOP 2D-detection results (a JSON list of ``scene_id``, ``image_id``, ``category_id``, ``bbox`` [x, y, w, h] px,
``score``, ``time`` s; the BOP 2D detection challenge format) written atomically; when the split has GT it prints
recall of the visible boxes (visib_fract >= 0.1, IoU >= 0.5, top box per part and image) and AP50.
``--image IMG --out DIR``: ``DIR/detections.json`` (same records, plus the keypoints) and ``DIR/overlay.png``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = ("Detect the parts in images (the part detector's boxes and surface keypoints): a BOP 2D-detection JSON "
        "over a dataset, or one image with an overlay.")


@dataclass(frozen=True)
class Config:
    out: Path = arg(help="--dataset: output detections JSON; --image: output folder (detections.json, overlay.png)")
    dataset: Path | None = arg(None, help="BOP dataset folder (its split's target images)")
    image: Path | None = arg(None, help="one RGB image instead of a dataset")
    split: str = arg("test", help="dataset split folder")
    models: Path | None = arg(None, help="models folder: restricts detections to its parts (default: DATASET/models; "
                              "none for --image: every part the detector knows)")
    weights: Path | None = arg(None, help="detector weights (default: the shipped LM-O detector)")
    top_k: int = arg(1, help="detections kept per part and image (1 for LM-O: one instance each)")
    min_score: float = arg(0.05, help="leave out detections scoring below this")
    threads: int = arg(1, help="torch CPU threads")


def _records(dets, scene_id: int, im_id: int, seconds: float, keypoints: bool = False) -> list[dict]:
    out = []
    for d in dets:
        x, y, w, h = d.box_xywh
        rec = {"scene_id": scene_id, "image_id": im_id, "category_id": d.obj_id,
               "bbox": [round(x + 0.5, 2), round(y + 0.5, 2), round(w, 2), round(h, 2)],  # BOP: first pixel
               "score": round(float(d.score), 5), "time": round(seconds, 4)}
        if keypoints:
            rec["keypoints_2d"] = [[round(float(u), 2), round(float(v), 2)] for u, v in d.extras["keypoints_2d"]]
        out.append(rec)
    return out


def draw_detections(rgb, dets, names: dict | None = None):
    """Boxes, labels and keypoints drawn on a copy of ``rgb`` (H, W, 3) uint8."""
    import cv2
    import numpy as np

    img = rgb.copy()
    rng = np.random.default_rng(3)
    for d in dets:
        col = tuple(int(c) for c in rng.integers(60, 256, 3))
        x0, y0, x1, y1 = (int(round(v)) for v in d.box_xyxy)
        cv2.rectangle(img, (x0, y0), (x1, y1), col, 2)
        cv2.putText(img, f"{d.obj_id}:{d.score:.2f}", (x0, max(y0 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1,
                    cv2.LINE_AA)
        for u, v in d.extras.get("keypoints_2d", []):
            cv2.circle(img, (int(round(u)), int(round(v))), 3, col, -1, cv2.LINE_AA)
    return img


def main(config: Config) -> int:
    import torch

    from partpose.data.catalog import Catalog
    from partpose.data.io import write_image_atomic, write_json_atomic
    from partpose.errors import InputError
    from partpose.estimators.base import Observation
    from partpose.estimators.detect.detector import DetectorStageConfig, KeypointDetectorStage

    if (config.dataset is None) == (config.image is None):
        raise InputError("give exactly one of --dataset DIR or --image IMG")
    if config.top_k < 1:
        raise InputError(f"--top-k must be >= 1, got {config.top_k}")
    torch.set_num_threads(max(config.threads, 1))
    stage = KeypointDetectorStage(DetectorStageConfig(config.weights, config.top_k, config.min_score))
    if config.image is not None:
        from partpose.data.io import read_image

        rgb = read_image(config.image)
        catalog = Catalog.from_dir(config.models) if config.models else None
        t0 = time.perf_counter()
        dets = stage.detect(Observation(rgb, _camera_for(rgb)), catalog)
        dt = time.perf_counter() - t0
        config.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(config.out / "detections.json", _records(dets, -1, -1, dt, keypoints=True))
        write_image_atomic(config.out / "overlay.png", draw_detections(rgb, dets))
        for d in dets:
            print(f"obj {d.obj_id:>3}  score {d.score:.3f}  box {tuple(round(v, 1) for v in d.box_xywh)}")
        print(f"{len(dets)} detections in {dt * 1000:.0f} ms; wrote {config.out / 'detections.json'} and "
              f"{config.out / 'overlay.png'}")
        return 0
    return _dataset(config, stage)


def _camera_for(rgb):
    """Detection needs no intrinsics; ``Observation`` wants a camera: a nominal pinhole of the image's size."""
    from partpose.geometry.camera import Camera

    h, w = rgb.shape[:2]
    return Camera([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], w, h)


def _dataset(config: Config, stage) -> int:
    from partpose.data.io import write_json_atomic
    from partpose.errors import InputError
    from partpose.train.deveval import detection_scores

    if not (config.dataset / config.split).is_dir():
        raise InputError(f"{config.dataset / config.split}: split folder not found")
    per_image: list = []
    res = detection_scores(stage, config.dataset, config.split, models=config.models, records=per_image,
                           progress=True)
    recs = [r for sid, im, found, dt in per_image for r in _records(found, sid, im, dt)]
    config.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(config.out, recs)
    ms = 1000 * sum(dt for *_, dt in per_image) / len(per_image)
    print(f"{len(recs)} detections on {len(per_image)} images ({ms:.0f} ms per image); wrote {config.out}")
    if res["n_gt"]:
        print(f"recall of the visible GT boxes (visib_fract >= 0.1, IoU >= 0.5, top box per part): "
              f"{res['recall']:.3f} of {res['n_gt']}; AP50 {res['ap50']:.3f}")
        print("per part: " + ", ".join(f"{o}: {r:.2f}" for o, r in res["per_object"].items()))
    return 0
