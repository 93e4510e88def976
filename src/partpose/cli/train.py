"""``partpose train --data SYNTH_DIR --out RUN_DIR [--config PRESET]``: train the keypoint-voting network
(presets lite0...) or the OA-Pose dense-correspondence network (presets dense_...) on BOP-format synthetic renders
(``partpose synth``). Resumes from RUN_DIR/last.pt when present."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = ("Train the keypoint network (lite0...) or the dense-correspondence network (dense_...) on synthetic BOP "
        "data (CPU default; AMP on GPU; torchrun for DDP).")


@dataclass(frozen=True)
class Config:
    data: Path = arg(help="BOP dataset folder from `partpose synth` (with models/ and the train split)")
    out: Path = arg(help="run folder: last.pt (resume), weights_*.pt, metrics.jsonl")
    config: str = arg("lite0", help="model preset: keypoint lite0, lite0_cbam, lite0_gates, lite0_cbam_gates, "
                                   "resnet18, resnet18_cbam, lite0_zoom (zoom-in box crops); dense dense_lite0, "
                                   "dense_lite0_noocc, dense_resnet18; part detector det_lite0, det_lite0_simam, "
                                   "det_lite0_seed000 (GAM+SimAM+GeIoU), det_lite0_kpdense (dense keypoint targets)")
    models: Path | None = arg(None, help="models folder (default: DATA/models)")
    split: str = arg("train_synth", help="training split folder inside DATA")
    batch_size: int = arg(8, help="images per step (per process)")
    max_images: int = arg(40000, help="training length in images seen (sets the cosine LR schedule)")
    lr: float = arg(1e-3, help="peak learning rate (AdamW)")
    workers: int = arg(1, help="data-loading worker processes")
    threads: int = arg(1, help="torch CPU threads (1 is fastest on a busy shared CPU)")
    ckpt_every_s: float = arg(300.0, help="seconds between checkpoints")
    dev_data: Path | None = arg(None, help="BOP dataset whose test split gives the learning curve (never trained on)")
    dev_every_images: int = arg(4000, help="images between dev evaluations (0: never)")
    device: str = arg("auto", help="auto, cpu, cuda, cuda:1 ...")
    crop: tuple[int, int] | None = arg(None, help="keypoint presets: training crop width and height in pixels, "
                                       "multiples of 32 (default: the preset's, 160 128)", metavar=("W", "H"))
    crops_per_image: int = arg(2, help="crops taken from each decoded training image (amortises decoding on CPU)")
    input_scale: float | None = arg(None, help="image resize factor for the network (default: the preset's)")
    seed: int = arg(0, help="random seed")
    limit_images: int = arg(0, help="train on the first N images only, fixed list (equal-budget comparisons)")
    progress: bool = arg(True, help="show a progress bar")
    init_weights: Path | None = arg(None, help="start from exported weights (e.g. src/partpose/assets/weights/"
                                    "detector_lmo.pt) in a new --out: the schedule restarts, the optimiser is fresh")


def main(config: Config) -> int:
    from partpose.errors import InputError
    from partpose.train.loop import TrainConfig, train
    from partpose.train.tasks import all_presets

    if config.config not in all_presets():
        raise InputError(f"unknown model preset {config.config!r}; choose from {', '.join(all_presets())}")
    dense = config.config.startswith(("dense", "det_"))
    if dense and (config.crop is not None or config.input_scale is not None):
        raise InputError("--crop and --input-scale apply to keypoint presets; dense and detector presets fix their input")
    if not config.data.is_dir():
        raise InputError(f"{config.data}: data folder not found")
    overrides = {}
    if config.crop is not None:
        if any(c <= 0 or c % 32 for c in config.crop):
            raise InputError(f"--crop needs W H, each a positive multiple of 32; got {config.crop[0]} {config.crop[1]}")
        overrides["crop_size"] = config.crop
    if config.input_scale is not None:
        if not config.input_scale > 0:
            raise InputError(f"--input-scale must be > 0, got {config.input_scale}")
        overrides["input_scale"] = config.input_scale
    res = train(TrainConfig(data=config.data, out=config.out, preset=config.config, models=config.models,
                            split=config.split, batch_size=config.batch_size, max_images=config.max_images,
                            lr=config.lr, num_workers=config.workers, threads=config.threads,
                            ckpt_every_s=config.ckpt_every_s, dev_data=config.dev_data,
                            dev_every_images=config.dev_every_images, device=config.device, seed=config.seed,
                            overrides=overrides, limit_items=config.limit_images, progress=config.progress,
                            crops_per_image=config.crops_per_image, init_weights=config.init_weights))
    import os

    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    print(f"done: {res['images_seen']} images, {res['step']} steps, last loss {res['last'].get('loss', float('nan')):.4f}"
          + (f", dev ADD(-S) 0.1d {res['dev']['add01_mean']:.3f}" if res.get("dev") else "")
          + (f", dev box recall {res['dev']['det_recall']:.3f}" if res.get("dev") and "det_recall" in res["dev"] else ""))
    print(f"weights: {config.out / 'weights_last.pt'}")
    return 0
