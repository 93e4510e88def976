"""Issue 16 ablation at equal training time: plain CycleGAN / + gradient loss / + hybrid attention / both (seed 000).

Each preset trains for ``--minutes`` (wall clock, one thread) with the same data, seed and network sizes, then one
``partpose realism report`` scores renders, every run's translated renders and real half vs real half: PSNR / SSIM
against real images and KID to real on EfficientNet-Lite0 features. Existing finished runs are not retrained.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_realism.py --out /work/data/realism_ablation --minutes 4

Real images default to the 40 LM-O dev images of test/000002 (images only, never their labels); every number
depends on them. Also prints the per-step and full-image (640x480) translation time of each preset.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PRESETS = ["cyclegan", "cyclegan+grad", "cyclegan+attn", "seed000"]


def timings(threads: int = 1) -> None:
    import numpy as np
    import torch

    from partpose.realism.trainer import Trainer, TrainSettings
    from partpose.realism.translate import translate_image

    rng = np.random.default_rng(0)
    ims = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(2)]
    for p in PRESETS:
        t = Trainer(TrainSettings(preset=p, threads=threads), ims, [[], []], ims, Path("/tmp/bench_realism_unused"))
        x, y = torch.from_numpy(t.sx.batch(4)), torch.from_numpy(t.sy.batch(4))
        t.train_step(x, y)
        t0 = time.perf_counter()
        for _ in range(3):
            t.train_step(x, y)
        step = (time.perf_counter() - t0) / 3
        t.G.eval()
        t0 = time.perf_counter()
        translate_image(t.G, ims[0])
        print(f"{p:>14}: {step:.2f} s / step (4 x 64 px patches per domain), {time.perf_counter() - t0:.2f} s / "
              f"640x480 image; load {os.getloadavg()[0]:.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--synthetic", type=Path, default=Path("/work/data/det_paste"))
    ap.add_argument("--real", type=Path, default=REPO.parent / "shared/data/lmo/test/000002/rgb")
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--images", type=int, default=16, help="synthetic images scored by the report")
    ap.add_argument("--presets", nargs="+", default=PRESETS, choices=PRESETS)
    ap.add_argument("--timings-only", action="store_true")
    a = ap.parse_args()
    timings()
    if a.timings_only:
        return 0
    exe = str(Path(sys.executable).with_name("partpose"))
    runs = []
    for p in a.presets:
        run = a.out / p.replace("+", "_")
        runs.append(str(run))
        if (run / "generator.pt").exists():
            continue
        subprocess.run([exe, "realism", "train", "--synthetic", str(a.synthetic), "--real", str(a.real), "--out",
                        str(run), "--preset", p, "--minutes", str(a.minutes)], check=True)
    subprocess.run([exe, "realism", "report", "--runs", *runs, "--synthetic", str(a.synthetic), "--real", str(a.real),
                    "--out", str(a.out / "report.md"), "--images", str(a.images)], check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
