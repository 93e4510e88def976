"""``partpose annotate --sequence DIR --models DIR --obj-ids 1,5 --out DATASET``: label a recorded sequence of
the user's parts with a ChArUco board as a BOP dataset; ``partpose annotate example --out DIR``: a rendered
sequence with its truth. See docs/annotate.md."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import add_dataclass_arguments, add_subverbs, arg, runner

HELP = "Label a board sequence (rgb/, depth/, camera.json, board.json) as a BOP dataset; 'example' writes one."


@dataclass(frozen=True)
class Config:
    sequence: Path | None = arg(None, help="sequence folder: rgb/, depth/ (optional), camera.json, board.json")
    models: Path | None = arg(None, help="CAD models folder (BOP models/, mm)")
    obj_ids: str | None = arg(None, help="parts in the scene, comma separated, e.g. 1,5")
    out: Path | None = arg(None, help="output BOP dataset folder (must not exist; written at the end)")
    init_pairs: Path | None = arg(None, help='JSON {"<obj_id>": {"model_mm": [[x,y,z],...], "scene_mm": [...]}}: '
                                  "3+ picked point pairs (scene: board frame, e.g. from report/scene.ply)")
    depth: bool = arg(True, help="use depth/ when present (--no-depth: multi-view RGB silhouette alignment)")
    refine_board: bool = arg(True, help="bundle adjustment also corrects the printed board's corners")
    voxel_mm: float = arg(1.5, help="TSDF voxel (mm)")
    report: bool = arg(True, help="write report/ (markdown + PNG) into the dataset")
    corner_noise_px: float = arg(0.0, help="add Gaussian noise (px) to detected corners (synthetic experiments)")
    seed: int = arg(0, help="seed for --corner-noise-px")


@dataclass(frozen=True)
class ExampleConfig:
    out: Path = arg(help="folder for rgb/, depth/, camera.json, board.json and truth/")
    seed: int = arg(0, help="random seed")
    frames: int = arg(30, help="number of frames")
    width: int = arg(640, help="image width (px)")
    height: int = arg(480, help="image height (px)")
    obj_ids: str = arg("1,5,6", help="LM-O parts placed on the board (examples/lmo_mini/models)")
    depth: bool = arg(True, help="write depth/ (with the synth sensor noise model)")
    models: Path | None = arg(None, help="models folder holding the --obj-ids (default: examples/lmo_mini/models)")


def parse_ids(text: str | None, flag: str = "--obj-ids") -> list[int]:
    from partpose.errors import InputError

    if not text or not text.strip():
        raise InputError(f"{flag}: give the part ids, e.g. {flag} 1,5")
    try:
        return [int(x) for x in text.replace(" ", ",").split(",") if x.strip()]
    except ValueError:
        raise InputError(f"{flag}: expected integers separated by commas, got {text!r}") from None


def main(config: Config) -> int:
    from dataclasses import replace

    from partpose.annotate.run import AnnotateSettings, annotate
    from partpose.errors import InputError

    missing = [f"--{n.replace('_', '-')}" for n in ("sequence", "models", "obj_ids", "out")
               if getattr(config, n) is None]
    if missing:
        raise InputError(f"missing {', '.join(missing)} (or use: partpose annotate example --out DIR)")
    s = AnnotateSettings()
    s = replace(s, use_depth=config.depth, report=config.report,
                poses=replace(s.poses, refine_board=config.refine_board, corner_noise_px=config.corner_noise_px,
                              seed=config.seed),
                fusion=replace(s.fusion, voxel_mm=config.voxel_mm))
    res = annotate(config.sequence, config.models, parse_ids(config.obj_ids), config.out, s, config.init_pairs)
    fr = res.poses.frames
    for f in fr:
        if f.dropped:
            print(f"dropped {f.name}: {f.dropped}")
    kept = [f.rms_px for f in fr if not f.dropped]
    print(f"{len(kept)} of {len(fr)} frames kept, reprojection median {sorted(kept)[len(kept) // 2]:.3f} px, "
          f"max {max(kept):.3f} px; {res.mode} alignment of {len(res.world_from_obj)} part(s)")
    steps = ", ".join(f"{k} {v / max(res.n_frames, 1):.3f}" for k, v in res.timings.items())
    print(f"time per frame (s): {steps}")
    print(f"-> {res.out} (report: {res.out / 'report' / 'report.md'})")
    return 0


def main_example(config: ExampleConfig) -> int:
    from dataclasses import replace

    from partpose.annotate.example import ExampleConfig as Ex
    from partpose.annotate.example import make_example, write_example
    from partpose.annotate.writer import check_out, staged

    ids = parse_ids(config.obj_ids)
    cfg = Ex(n_frames=config.frames, width=config.width, height=config.height,
             f_px=600.0 * config.width / 640.0, obj_ids=tuple(ids), depth=config.depth)
    if config.models is not None:
        cfg = replace(cfg, models_dir=config.models)
    check_out(config.out)
    seq = make_example(cfg, seed=config.seed)
    with staged(config.out) as tmp:
        write_example(seq, tmp, cfg.depth_scale)
    o = config.out
    print(f"wrote {config.frames} frames of parts {ids} on a board to {o} (truth in {o}/truth/); try:\n"
          f"  partpose annotate --sequence {o} --models {cfg.models_dir} --obj-ids {config.obj_ids} "
          f"--out {o}_bop\n  partpose eval {o}_bop {o}/truth/results.csv --out {o}_eval")
    return 0


def add_subcommands(parser: argparse.ArgumentParser) -> None:
    """The bare form (``partpose annotate --sequence ...``) and ``partpose annotate example --out DIR``."""
    parser.description = HELP
    parser.usage = ("partpose annotate --sequence DIR --models DIR --obj-ids 1,5 --out DATASET [options]\n"
                    "       partpose annotate example --out DIR [--seed S] [options]")
    add_dataclass_arguments(parser, Config)
    parser.set_defaults(_run=runner(Config, main))
    add_subverbs(parser, [("example", ExampleConfig, main_example, "write a rendered board sequence of LM-O parts "
                           "with its truth (in OUT/truth/)")], required=False)
