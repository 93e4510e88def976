"""``partpose realism train|apply|report``: sim-to-real image translation (seed 000's improved CycleGAN)."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import add_subverbs, arg

HELP = "Sim-to-real translation of renders (CycleGAN + gradient loss + hybrid attention): train, apply, report."
PRESET_NAMES = ["cyclegan", "cyclegan+grad", "cyclegan+attn", "seed000"]
REAL_NOTE = ("Real images are unlabelled camera images; for LM-O only the 40 dev images of test/000002 (images, "
             "never their labels), so every number here depends on them.")


@dataclass(frozen=True)
class TrainConfig:
    synthetic: Path = arg(help="BOP dataset of renders / paste scenes (every <split>/<scene>/rgb image)")
    real: Path = arg(help="folder of unlabelled images of the target camera")
    out: Path = arg(help="run folder (checkpoint.pt, generator.pt, samples.png, log.jsonl, run.json); an existing "
                    "run is resumed up to --minutes in total")
    preset: str = arg("seed000", help="cyclegan: plain; +grad: seed 000's gradient loss; +attn: hybrid attention; "
                      "seed000: both (default)", choices=PRESET_NAMES)
    minutes: float = arg(5.0, help="total training wall-clock budget, resumed time included")
    patch_px: int = arg(64, help="square training patch size (px, multiple of 4)")
    batch: int = arg(4, help="patches per step and domain")
    blocks: int = arg(3, help="residual blocks per generator")
    ngf: int = arg(16, help="generator base width")
    alpha_grad: float = arg(5.0, help="weight alpha of the gradient loss (seed 000 eq. 1; the seed gives no value)")
    lambda_cyc: float = arg(10.0, help="cycle-consistency weight")
    lambda_id: float = arg(0.0, help="identity loss weight (CycleGAN's 0.5 lambda_cyc; 0: off, saves 2 passes)")
    max_synthetic: int = arg(200, help="synthetic images held in memory (reproducible random subset; 0: all)")
    seed: int = arg(0, help="random seed")
    threads: int = arg(1, help="torch CPU threads")
    checkpoint_s: float = arg(60.0, help="seconds between checkpoints and contact sheets")


@dataclass(frozen=True)
class ApplyConfig:
    run: Path = arg(help="run folder from `realism train`")
    data: Path = arg(help="BOP dataset to translate (read only)")
    out: Path = arg(help="new BOP dataset: translated rgb, every other file byte-identical (hard link or copy)")
    scenes: tuple[int, ...] | None = arg(None, help="only these scene ids of each split (default: all)", metavar="ID")
    threads: int = arg(1, help="torch CPU threads")


@dataclass(frozen=True)
class ReportConfig:
    runs: tuple[Path, ...] = arg(help="run folders to compare", metavar="RUN")
    synthetic: Path = arg(help="BOP dataset of renders")
    real: Path = arg(help="folder of unlabelled images of the target camera")
    out: Path = arg(help="report .md (a .json with the same stem is written beside it)")
    images: int = arg(20, help="synthetic images scored (reproducible random subset)")
    seed: int = arg(1, help="seed of the image subset (different from training's default 0)")
    threads: int = arg(1, help="torch CPU threads")


def main_train(config: TrainConfig) -> int:
    from partpose.realism.patches import boxes_for, read_all, real_image_paths, subset, synthetic_image_paths
    from partpose.realism.trainer import Trainer, TrainSettings

    fields = {f.name for f in dataclasses.fields(TrainSettings)}
    settings = TrainSettings(**{k: v for k, v in dataclasses.asdict(config).items() if k in fields},
                             sample_s=config.checkpoint_s)
    synth_paths = subset(synthetic_image_paths(config.synthetic), config.max_synthetic, config.seed)
    real_paths = real_image_paths(config.real)
    print(f"realism train {settings.preset}: {len(synth_paths)} synthetic images from {config.synthetic}, "
          f"{len(real_paths)} real images from {config.real}; {settings.minutes:g} min budget")
    trainer = Trainer(settings, read_all(synth_paths), [boxes_for(p) for p in synth_paths], read_all(real_paths),
                      config.out)
    if trainer.step:
        print(f"resuming {config.out} at step {trainer.step} ({trainer.elapsed_s:.0f} s trained)")
    summary = trainer.fit()
    print(f"{summary['steps']} steps ({summary['patches_seen']} patches per domain) in {summary['elapsed_s']} s "
          f"-> {config.out}/generator.pt, samples.png")
    return 0


def main_apply(config: ApplyConfig) -> int:
    import torch

    from partpose.realism.trainer import load_generator
    from partpose.realism.translate import apply_dataset

    torch.set_num_threads(config.threads)
    g, s = load_generator(config.run)
    rep = apply_dataset(g, config.data, config.out, list(config.scenes) if config.scenes else None)
    print(f"translated {rep['images_translated']} images with {s.preset}, {rep['files_linked_or_copied']} other "
          f"files kept byte-identical -> {config.out}")
    print(f"geometry: shift median {rep['shift_px_median']:.3f} px (max {rep['shift_px_max']:.3f}); edge strength on "
          f"mask boundaries / image mean: before {rep['edge_ratio_before_mean']}, after {rep['edge_ratio_after_mean']}")
    return 0


def main_report(config: ReportConfig) -> int:
    import torch

    from partpose.data.io import read_image, write_json_atomic, write_text_atomic
    from partpose.realism.patches import read_all, real_image_paths, subset, synthetic_image_paths
    from partpose.realism.report import ablation_rows, markdown

    torch.set_num_threads(config.threads)
    paths = subset(synthetic_image_paths(config.synthetic), config.images, config.seed)
    synth = read_all(paths)
    masks = [[read_image(m, "gray") > 127 for m in sorted((p.parent.parent / "mask_visib").glob(f"{p.stem}_*.png"))]
             for p in paths]
    real = read_all(real_image_paths(config.real))
    rows = ablation_rows(list(config.runs), synth, real, masks)
    note = (f"{len(synth)} synthetic images of {config.synthetic} (seed {config.seed}), {len(real)} real images of "
            f"{config.real}. PSNR/SSIM: image i vs real image i mod {len(real)} (unpaired). KID: unbiased "
            f"polynomial-kernel MMD^2 on EfficientNet-Lite0 features. Shift: phase correlation input vs output; "
            f"mask-edge kept: edge strength on visible-mask boundaries after / before translation. " + REAL_NOTE)
    md = markdown(rows, note)
    write_text_atomic(config.out, md)
    write_json_atomic(Path(config.out).with_suffix(".json"), {"rows": rows, "note": note})
    print(md)
    return 0


def add_subcommands(parser: argparse.ArgumentParser) -> None:
    add_subverbs(parser, (
        ("train", TrainConfig, main_train, "train an unpaired renders -> real translation on patches (resumable)"),
        ("apply", ApplyConfig, main_apply, "write a BOP dataset with translated images, labels untouched"),
        ("report", ReportConfig, main_report, "PSNR / SSIM / KID of renders, translated renders and real images"),
    ))
