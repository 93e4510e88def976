"""Annotation accuracy and time per step on rendered board sequences (``partpose.annotate.example``).

Per run: a sequence of ``--frames`` frames (640 x 480, LM-O parts 1, 5, 6 on a 14 x 10 ChArUco board, the synth
sensor depth noise model, 0.2 px Gaussian corner noise), annotated with depth (TSDF + CAD registration) and
without (multi-view silhouettes). Prints the camera errors (the board centre's position error in the camera
frame, the camera centre's error and the rotation angle), the part errors (world_from_obj), the mask IoU against
the rendered truth, the BOP19 AR of the truth scored on the written dataset (``partpose eval``), and the time per
frame of each step.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_annotate.py --frames 24 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def camera_errors(res, ex) -> np.ndarray:
    """(F, 3): board-centre error (mm), camera-centre error (mm), rotation (deg) per kept frame."""
    from partpose.geometry.rotations import rotation_angle_deg

    c = np.array([ex.board.size_mm[0] / 2, ex.board.size_mm[1] / 2, 0.0])
    out = []
    for i, cw in res.cam_from_world.items():
        t = ex.cam_from_world[i]
        out.append([np.linalg.norm(cw.apply(c) - t.apply(c)), np.linalg.norm(cw.inverse().t - t.inverse().t),
                    rotation_angle_deg(cw.R, t.R)])
    return np.array(out)


def part_errors(res, ex) -> dict[int, tuple[float, float]]:
    from partpose.geometry.rotations import rotation_angle_deg

    return {o: (float(np.linalg.norm(P.t - ex.world_from_obj[o].t)),
                float(rotation_angle_deg(P.R, ex.world_from_obj[o].R))) for o, P in res.world_from_obj.items()}


def mask_ious(out: Path, ex) -> tuple[np.ndarray, np.ndarray]:
    """IoU of each written visible mask with the rendered truth (truth of >= 200 px) and the truth's size (px)."""
    from partpose.data.bop import BopDataset
    from partpose.data.io import read_image

    ds = BopDataset(out)
    ious, sizes = [], []
    for im in ds.image_ids(1):
        for k, _g in enumerate(ds.gt(1, im)):
            t = ex.masks_visib[im][k]
            if t.sum() < 200:
                continue
            m = read_image(ds.mask_path(1, im, k), "gray") > 0
            ious.append((m & t).sum() / max((m | t).sum(), 1))
            sizes.append(int(t.sum()))
    return np.array(ious), np.array(sizes)


def eval_truth(out: Path, seq_dir: Path, tmp: Path) -> dict:
    from partpose.cli.main import main

    rc = main(["eval", str(out), str(seq_dir / "truth" / "results.csv"), "--out", str(tmp)])
    assert rc == 0
    return json.loads((tmp / "scores.json").read_text())


def run(frames: int, seed: int, multiview: bool, work: Path) -> None:
    from partpose.annotate.example import ExampleConfig, make_example, write_example
    from partpose.annotate.run import AnnotateSettings, annotate

    cfg = ExampleConfig(n_frames=frames)
    t0 = time.perf_counter()
    ex = make_example(cfg, seed=seed)
    seq_dir = write_example(ex, work / f"seq{seed}", cfg.depth_scale)
    print(f"\n== seed {seed}: {frames} frames {cfg.width}x{cfg.height}, parts {cfg.obj_ids} "
          f"(rendered in {time.perf_counter() - t0:.1f} s)")
    s = AnnotateSettings()
    s = replace(s, poses=replace(s.poses, corner_noise_px=0.2))
    modes = [("depth", s)] + ([("multiview", replace(s, use_depth=False))] if multiview else [])
    for name, st in modes:
        out = work / f"bop{seed}_{name}"
        t0 = time.perf_counter()
        res = annotate(seq_dir, cfg.models_dir, list(cfg.obj_ids), out, st, quiet=True)
        total = time.perf_counter() - t0
        ce = camera_errors(res, ex)
        pe = part_errors(res, ex)
        ious, sizes = mask_ious(out, ex)
        big = sizes >= 1000
        sc = eval_truth(out, seq_dir, work / f"eval{seed}_{name}")
        dropped = [f"{f.name} ({f.dropped})" for f in res.poses.frames if f.dropped]
        print(f"-- {name}: {len(res.cam_from_world)}/{frames} frames kept" + (f", dropped {dropped}" if dropped else ""))
        print(f"   cameras: board centre max {ce[:, 0].max():.3f} mm (mean {ce[:, 0].mean():.3f}), camera centre "
              f"max {ce[:, 1].max():.3f} mm (mean {ce[:, 1].mean():.3f}), rotation max {ce[:, 2].max():.4f} deg "
              f"(mean {ce[:, 2].mean():.4f})")
        print("   parts:   " + ", ".join(f"obj {o}: {mm:.3f} mm / {deg:.3f} deg" for o, (mm, deg) in pe.items()))
        print(f"   masks:   IoU min {ious.min():.4f} mean {ious.mean():.4f} over {len(ious)} visible masks of >= 200 px; "
              f"min {ious[big].min():.4f} over the {big.sum()} of >= 1000 px; smallest IoU at "
              f"{sizes[np.argmin(ious)]} px")
        vsd = "n/a (no depth)" if sc["ar_vsd"] is None else f"{sc['ar_vsd']:.4f}"
        print(f"   eval of the truth on the written dataset: AR {sc['ar']:.4f} (VSD {vsd}, MSSD "
              f"{sc['ar_mssd']:.4f}, MSPD {sc['ar_mspd']:.4f}), {sc['n_targets']} targets")
        steps = ", ".join(f"{k} {v / frames * 1000:.0f}" for k, v in res.timings.items())
        print(f"   time per frame (ms): {steps}; total {total:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--no-multiview", action="store_true", help="skip the RGB-only run")
    a = ap.parse_args()
    print(f"load: {os.getloadavg()[0]:.2f} (1 min), OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    with tempfile.TemporaryDirectory() as d:
        for seed in a.seeds:
            run(a.frames, seed, not a.no_multiview, Path(d))


if __name__ == "__main__":
    main()
