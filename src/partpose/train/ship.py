"""Copy a run's inference weights into the package (``assets/weights``) with its recipe and learning curve.

    python -m partpose.train.ship RUN_DIR [--weights weights_last.pt] [--name keypointnet_lmo] [--recipe keypoint]
    python -m partpose.train.ship runs/dense_lite0 --name densenet_lmo --recipe dense
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "weights"

RECIPE = {
    "data": [
        "partpose synth --models ../shared/data/lmo/models --out data_synth/lmo_flying --scene flying --seed 0 "
        "(first 699 images; written by the synth developer, LM-O camera, 640x480, jpg, 0-3 distractors)",
        "partpose synth --models ../shared/data/lmo/models --out data_synth/lmo_kp --images 2500 --seed 7 "
        "--scene flying --workers 1",
        "data_synth/lmo_union/train_synth/00000{0..3}: symlinks to lmo_flying/000000 and lmo_kp/00000{0,1,2}; "
        "models -> lmo_kp/models (copies of ../shared/data/lmo/models)",
    ],
    "train": "partpose train --data data_synth/lmo_union --out runs/lmo_lite0 --config lite0 --max-images 64000 "
             "--batch-size 8 --workers 1 --threads 1 --ckpt-every-s 240 --dev-data ../shared/data/lmo "
             "--dev-every-images 4000",
    "schedule_history": [
        "0-4000 images: --data data_synth/lmo_flying (699 images, synth stopped), --max-images 80000",
        "4000-7280: --data data_synth/lmo_union (lmo_kp being written, rescanned every epoch), --max-images 80000",
        "7280-11600: --max-images 36000 (CPU shared with 5 developers: ~2-20 img/s)",
        "11600-16800: --max-images 22000",
        "16800-24960: --max-images 48000 (machine got quieter)",
        "24960-end: --max-images 64000",
    ],
    "notes": "renders only (no real images); the 40 LM-O test images are used for the dev curve only. Each change "
             "of --max-images is a kill (SIGTERM checkpoints) + resume from runs/lmo_lite0/last.pt; the learning "
             "rate is a function of (images seen, --max-images), so the exact LR at every step is in metrics.jsonl.",
}


DENSE_RECIPE = {
    "data": RECIPE["data"],
    "train": "partpose train --data data_synth/lmo_union --out runs/dense_lite0 --config dense_lite0 --batch-size 16 "
             "--max-images 32000 --workers 1 --threads 1 --crops-per-image 4 --dev-data ../shared/data/lmo "
             "--dev-every-images 8000 --ckpt-every-s 300 --no-progress",
    "schedule_history": [
        "0-32000 crops: runs/dense_lite0, the command above (--max-images 32000), beside runs/dense_lite0_noocc; "
        "this is the equal-budget ablation model (benchmarks/ablation_dense.py, docs/dense.md)",
        "32000-33280: runs/dense_lite0_64k (copy of last.pt), --threads 2 --max-images 48000 (stopped: time allowed "
        "more)",
        "33280-64000: same run resumed with --max-images 64000 --threads 2 --dev-every-images 100000 (the keypoint "
        "model's budget); the LR follows cosine(images seen, --max-images), so it rose from 2e-5 to 4.8e-4 at 32000",
    ],
    "notes": "renders only (no real images); 2-core CPU box (~6-25 crops/s depending on the other jobs). Boxes at "
             "inference come from the shipped keypoint model's instance masks.",
}

DETECTOR_RECIPE = {
    "data": [
        "partpose synth --models examples/lmo_mini/models --out /work/data/det_flying --images 1600 --seed 21 "
        "--scene flying --workers 2",
        "partpose synth --models examples/lmo_mini/models --out /work/data/det_paste --images 1500 --seed 22 "
        "--scene paste --paste-bank 48 --parts-per-scene 8 --workers 2",
        "/work/data/det_union/train_synth/00000{0..3}: symlinks to det_flying/00000{0,1} and det_paste/00000{0,1}; "
        "models -> examples/lmo_mini/models (the 8 LM-O parts)",
    ],
    "train": "partpose train --data /work/data/det_union --out /work/runs/det_lmo --config det_lite0 "
             "--max-images 30000 --batch-size 8 --workers 1 --threads 1 --dev-data ../shared/data/lmo "
             "--dev-every-images 3000 --crops-per-image 1 --ckpt-every-s 240 --no-progress",
    "schedule_history": [
        "0-400 images: --max-images 30000 (machine loaded by 3 other jobs: 2.5-3.5 img/s)",
        "400-1360: --max-images 20000 (resumed from last.pt; training process given scheduler priority)",
        "1360-end: --max-images 30000 (5.5 img/s)",
    ],
    "notes": "renders only (no real images); the 40 LM-O test images are used for the dev curve only (box recall, "
             "AP50, ADD(-S) of yolo-keypoints). 2-core CPU box, one thread.",
}

ZOOM_RECIPE = {
    "data": DETECTOR_RECIPE["data"],
    "init": "src/partpose/assets/weights/keypointnet_lmo.pt (the shipped whole-image keypoint network, 64k crops; "
            "its RECIPE) -- the zoom network continues it on zoom-in crops",
    "train": "partpose train --data /work/data/det_union --out /work/runs/lmo_lite0_zoom --config lite0_zoom "
             "--init-weights src/partpose/assets/weights/keypointnet_lmo.pt --max-images 64000 --batch-size 8 "
             "--workers 1 --threads 1 --ckpt-every-s 240 --dev-data ../shared/data/lmo --dev-every-images 8000",
    "schedule_history": [
        "0-24000 crops: session 5, the command above (14.5 crops/s alone on the 2-core box); stopped (SIGTERM) at "
        "the end of the session",
        "24000-64000: session 6, the same command resumed from last.pt",
    ],
    "notes": "renders only (no real images); the 40 LM-O test images are used for the dev curve only (part-detector "
             "boxes and GT boxes). 192x192 crops, 1.95 px per output cell at the median LM-O box.",
}

RECIPES = {"keypoint": RECIPE, "dense": DENSE_RECIPE, "detector": DETECTOR_RECIPE, "zoom": ZOOM_RECIPE}


def ship(run, weights_name: str = "weights_last.pt", name: str = "keypointnet_lmo", recipe: dict = RECIPE) -> Path:
    import torch

    from partpose.train.curve import read_curve, smooth_train

    run = Path(run)
    ASSETS.mkdir(parents=True, exist_ok=True)
    dst = ASSETS / f"{name}.pt"
    shutil.copyfile(run / weights_name, dst)
    payload = torch.load(dst, map_location="cpu", weights_only=False)
    curve = read_curve(run)
    extra = payload.get("extra", payload)  # the detector keeps its extras at the top level
    meta = {"weights": dst.name, "source": str(run / weights_name),
            "preset": payload["config"].get("name", extra.get("preset")),
            "obj_ids": payload["obj_ids"], "images_seen": extra.get("images_seen"),
            "size_bytes": dst.stat().st_size, "recipe": recipe, "learning_curve_dev_add01": curve["dev"],
            "train_loss_smoothed": smooth_train(curve["train"], 2000)}
    (ASSETS / f"{name}.json").write_text(json.dumps(meta, indent=1))
    return dst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("run")
    ap.add_argument("--weights", default="weights_last.pt")
    ap.add_argument("--name", default="keypointnet_lmo", help="file name in assets/weights (no suffix)")
    ap.add_argument("--recipe", default="keypoint", choices=sorted(RECIPES))
    a = ap.parse_args(argv)
    print(ship(a.run, a.weights, a.name, RECIPES[a.recipe]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
