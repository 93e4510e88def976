"""Synthetic data throughput: 640x480 bin scenes with 10 parts (LM-O models), 1 and 2 workers.

    .venv/bin/python benchmarks/bench_synth.py [--images 60] [--scene bin|flying|table|paste] [--workers 1 2]
                                               [--models ../shared/data/lmo/models] [--profile]

Prints the model preparation time with a cold and a warm mesh cache, images/s including physics, rendering,
sensor effects and writing (whole run after model preparation, and steady state after the first result), plus a
per-stage breakdown of one worker (``--profile``: also the cProfile top functions of those images).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def stage_breakdown(models_dir, settings, prepared, n: int = 10, profile: bool = False) -> dict:
    """Seconds per image of each stage, measured in this process (one worker)."""
    import numpy as np

    import partpose.synth.engine as E
    from partpose.synth.sampling import image_rng

    out = tempfile.mkdtemp(prefix="bench_synth_stage_")
    w = E.Worker(E.WorkerSpec(settings, out, prepared[0], prepared[1], str(models_dir)))
    times = {"physics (per arrangement / views)": 0.0, "render + annotate + write": 0.0}
    lay = w.layout
    orig_write = lay.write_image
    t_write = [0.0]

    def timed_write(*a, **k):
        t = time.perf_counter()
        orig_write(*a, **k)
        t_write[0] += time.perf_counter() - t

    lay.write_image = timed_write
    w.make_unit(0, [0])  # warm up (JIT of shaders)
    t_write[0] = 0.0
    n_units = max(1, n // settings.unit_size())
    prof = None
    if profile:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
    for u in range(1, n_units + 1):
        t = time.perf_counter()
        arr = w.scenes.arrangement(u) if settings.scene in ("bin", "table") else None
        times["physics (per arrangement / views)"] += time.perf_counter() - t
        t = time.perf_counter()
        for i in range(u * settings.unit_size(), (u + 1) * settings.unit_size()):
            rng = image_rng(settings.seed, i)
            if settings.scene == "paste":
                w.paste_image(i, rng)
                continue
            parts, others = w.scenes.view(rng, *arr) if arr else w.scenes.flying(rng)
            w.render_image(i, rng, parts, others)
        times["render + annotate + write"] += time.perf_counter() - t
    if prof is not None:
        import pstats

        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)
    n_img = n_units * settings.unit_size()
    shutil.rmtree(out, ignore_errors=True)
    res = {k: v / n_img for k, v in times.items()}
    res["  of which file writing"] = t_write[0] / n_img
    res["_n"] = n_img
    return {k: float(np.round(v, 4)) for k, v in res.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default=str(REPO.parent / "shared" / "data" / "lmo" / "models"))
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--scene", default="bin")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()

    from partpose.synth.engine import SynthSettings, generate, prepare_models

    s = SynthSettings(scene=args.scene, parts_per_scene=10, views_per_scene=10, distractors=(0, 3))
    cold = tempfile.mkdtemp(prefix="bench_synth_cache_")
    t = time.perf_counter()
    prepare_models(args.models, s, cache=cold)
    t_cold = time.perf_counter() - t
    shutil.rmtree(cold, ignore_errors=True)
    t = time.perf_counter()
    prepared = prepare_models(args.models, s)  # the user cache (filled on the first call)
    prepared = prepare_models(args.models, s)
    print(f"model preparation (load + decimate to {s.render_faces} faces + hulls): {t_cold:.1f} s cold cache, "
          f"{(time.perf_counter() - t) / 2:.2f} s cached")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (shared)")
    for w in args.workers:
        out = tempfile.mkdtemp(prefix="bench_synth_")
        rep = generate(args.models, out, args.images, s, workers=w, progress=False, prepared=prepared)
        print(f"{args.scene} 640x480, 10 parts, {w} worker(s): {rep.made} images in {rep.seconds:.1f} s = "
              f"{rep.images_per_s:.2f} images/s (steady state {rep.steady_images_per_s:.2f} images/s)")
        shutil.rmtree(out, ignore_errors=True)
    print("per-image stage times (1 worker, s):", stage_breakdown(args.models, s, prepared, profile=args.profile))


if __name__ == "__main__":
    main()
