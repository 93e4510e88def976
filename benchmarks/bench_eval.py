"""``partpose eval`` beside bop_toolkit's ``eval_bop19_pose.py`` on the same results CSV: times and scores of both.

The results CSV (``perturbed_lmo-test.csv``, unless ``--csv``) holds, for every target, its GT pose moved by one of
11 perturbation levels (level = target index mod 11, ``LEVELS``: rotation about a random axis, translation in a
random direction; seed 0). Both tools read it from one scratch BOP layout (``<tmp>/lmo``: symlinks to the dataset,
the targets file) so they see the same files. bop_toolkit's VSD needs a depth image for every target image: images
without a depth frame get an all-zero one there (no measurement: every rendered pixel counts as visible, BOP19
mode), for both tools alike. bop_toolkit runs as a subprocess with its own Python (``--bop-python``), one worker,
vispy renderer (``EGL_PLATFORM=surfaceless``); partpose runs in this process with ``visib_gt_min=-1``, the value
``eval_bop19_pose.py`` passes. Both single-threaded (``OMP_NUM_THREADS=1``, llvmpipe ``LP_NUM_THREADS=1``), one
after the other in the same run. Without ``--bop-toolkit`` only partpose's numbers are printed.

``--fixture OUT.json`` writes the regression fixture of tests/eval/test_vsd_bop_toolkit.py instead: on
examples/lmo_mini image 3 (real depth), ``FIXTURE_LEVELS`` result files with one estimate per part; bop_toolkit's
per-target VSD (every tau) and AR per file, with the poses and the command that made them.

Usage: python benchmarks/bench_eval.py [--dataset DIR] [--csv CSV] [--bop-toolkit SRC --bop-python PY]
       python benchmarks/bench_eval.py --fixture tests/eval/vsd_bop_toolkit.json --bop-toolkit SRC --bop-python PY
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # before numpy / the GL driver start their threads

import argparse  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: (rotation deg, translation mm) of the perturbation levels; level 0 is the GT pose itself.
LEVELS = tuple((1.5 * k, 2.0 * k) for k in range(11))
FIXTURE_LEVELS = (0, 2, 4, 7, 10)
SCORE_KEYS = (("ar", "bop19_average_recall"), ("ar_vsd", "bop19_average_recall_vsd"),
              ("ar_mssd", "bop19_average_recall_mssd"), ("ar_mspd", "bop19_average_recall_mspd"))


def perturb(pose, level: int, rng):
    """``pose`` moved by ``LEVELS[level]``: a rotation about a random axis through the object origin, then a
    translation in a random direction (camera frame, mm)."""
    from partpose.geometry.pose import Pose
    from partpose.geometry.rotations import axis_angle_to_rotmat

    deg, mm = LEVELS[level]
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    axis, direction = axis / np.linalg.norm(axis), direction / np.linalg.norm(direction)
    R = axis_angle_to_rotmat(axis * np.radians(deg)) @ pose.R
    return Pose(R, pose.t + mm * direction)


def make_layout(src: Path, dst: Path, targets: list, zero_depth: bool) -> Path:
    """Scratch BOP root ``dst/lmo`` (bop_toolkit takes the dataset name from the CSV name) with symlinks to
    ``src``, ``targets.json``, and zero depth PNGs for target images without depth when ``zero_depth``."""
    import cv2

    root = dst / "lmo"
    root.mkdir(parents=True)
    for name in ("models", "models_eval", "camera.json"):
        if (src / name).exists():
            (root / name).symlink_to((src / name).resolve())
    (root / "targets.json").write_text(json.dumps(targets))
    cam = json.loads((src / "camera.json").read_text())
    for scene in sorted({t["scene_id"] for t in targets}):
        s_src, s_dst = src / "test" / f"{scene:06d}", root / "test" / f"{scene:06d}"
        (s_dst / "depth").mkdir(parents=True)
        for f in s_src.iterdir():
            if f.name != "depth":
                (s_dst / f.name).symlink_to(f.resolve())
        for f in (s_src / "depth").glob("*.png"):
            (s_dst / "depth" / f.name).symlink_to(f.resolve())
        for t in targets:
            p = s_dst / "depth" / f"{t['im_id']:06d}.png"
            if zero_depth and t["scene_id"] == scene and not p.exists():
                cv2.imwrite(str(p), np.zeros((cam["height"], cam["width"]), np.uint16))
    return root


def has_depth_targets(src: Path, targets: list) -> list:
    return [t for t in targets if (src / "test" / f"{t['scene_id']:06d}" / "depth" / f"{t['im_id']:06d}.png").exists()]


def run_partpose(root: Path, csvs: list[Path], **opts) -> dict:
    """``evaluate`` on each CSV -> {csv name: {"scores", "vsd" {obj_id: [10 taus]} (image 3 style: one GT per
    object), "time_s"}} with the time of reading, loading and evaluating (not the report files)."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.results import read_results_csv
    from partpose.eval.bop19 import EvalOptions, evaluate

    out = {}
    for csv in csvs:
        t0 = time.perf_counter()
        ds = BopDataset(root)
        res = evaluate(ds, read_results_csv(csv), Catalog.from_dir(ds.models_eval_dir),
                       EvalOptions(targets_name="targets.json", visib_gt_min=-1, **opts))
        dt = time.perf_counter() - t0
        vsd = {(r["im_id"], r["obj_id"]): r["errors"]["vsd"] for r in res.records
               if r["errors"] and r["errors"].get("vsd")}
        out[csv.name] = {"scores": {k: res.scores[k] for k, _ in SCORE_KEYS}, "vsd": vsd, "time_s": dt,
                         "timings": res.timings}
    return out


def bop_env(bop_src: Path, bop_python: Path, data: Path, results: Path, evals: Path) -> dict:
    env = dict(os.environ)
    # eval_bop19_pose.py starts its steps as plain "python": put the bop_toolkit environment first on PATH
    env.update(PATH=f"{Path(bop_python).parent}{os.pathsep}{env.get('PATH', '')}", PYTHONPATH=str(bop_src),
               EGL_PLATFORM="surfaceless", PYOPENGL_PLATFORM="egl", BOP_PATH=str(data),
               BOP_RESULTS_PATH=str(results), BOP_EVAL_PATH=str(evals))
    return env


def run_bop_toolkit(bop_src: Path, bop_python: Path, data: Path, csvs: list[Path], work: Path) -> dict:
    """eval_bop19_pose.py on all ``csvs`` in one call -> {csv name: {"scores", "vsd", "time_s",
    "errors_s"}}; ``time_s`` from its log (whole evaluation of that file), ``errors_s`` its error calculation."""
    results, evals = work / "results", work / "eval"
    results.mkdir()
    evals.mkdir()
    for c in csvs:
        (results / c.name).symlink_to(c.resolve())
    cmd = [str(bop_python), str(bop_src / "scripts" / "eval_bop19_pose.py"), "--renderer_type=vispy",
           "--result_filenames=" + ",".join(c.name for c in csvs), "--num_workers=1",
           "--targets_filename=targets.json"]
    log = work / "bop_toolkit.log"
    with open(log, "w") as f:
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, env=bop_env(bop_src, bop_python, data,
                                                                                  results, evals))
    text = log.read_text()
    if rc != 0:
        raise RuntimeError(f"bop_toolkit failed (exit {rc}); the end of {log}:\n" + text[-2000:])
    took = {m[0]: float(m[1]) for m in re.findall(r"Evaluation of (\S+) took ([0-9.]+)s", text)}
    err_s = [float(x) for x in re.findall(r"Calculation of errors for \d+ estimates took ([0-9.]+)s", text)]
    out = {}
    for i, c in enumerate(csvs):
        name = c.stem
        s = json.loads((evals / name / "scores_bop19.json").read_text())
        vsd: dict = {}
        for d in sorted((evals / name).glob("error=vsd_*_tau=*")):
            for e in json.loads(next(d.glob("errors_*.json")).read_text()):
                for err in e["errors"].values():  # one GT per object in these images
                    vsd.setdefault((e["im_id"], e["obj_id"]), []).append(float(err[0]))
        out[c.name] = {"scores": {k: float(s[b]) for k, b in SCORE_KEYS}, "vsd": vsd, "time_s": took[c.name],
                       "errors_s": sum(err_s[3 * i : 3 * i + 3])}
    return out


def gt_rows(root: Path, targets: list, level_of, rng) -> list:
    """One PoseResult per target: its first GT instance moved by ``level_of(index)``."""
    from partpose.data.bop import BopDataset
    from partpose.data.results import PoseResult

    ds = BopDataset(root)
    rows = []
    for i, t in enumerate(targets):
        g = next(g for g in ds.gt(t["scene_id"], t["im_id"]) if g.obj_id == t["obj_id"])
        rows.append(PoseResult(t["scene_id"], t["im_id"], t["obj_id"], 1.0, perturb(g.cam_from_obj, level_of(i), rng)))
    return rows


BOP19_TIMINGS = ("vsd", "mssd", "mspd")  # partpose's share of the work bop_toolkit does (plus loading, matching)


def compare(pp: dict, bt: dict | None, label: str = "partpose") -> None:
    for name, p in pp.items():
        s, pad = p["scores"], " " * len(name)
        print(f"{name}: {label:24s}" + "  ".join(f"{k} {s[k]:.6f}" for k, _ in SCORE_KEYS) + f"  {p['time_s']:6.2f} s")
        if bt is None:
            continue
        b = bt[name]
        print(f"{pad}  {'bop_toolkit':24s}" + "  ".join(f"{k} {b['scores'][k]:.6f}" for k, _ in SCORE_KEYS)
              + f"  {b['time_s']:6.2f} s (error calculation {b['errors_s']:.2f} s)")
        d = [abs(a - c) for k in p["vsd"] for a, c in zip(p["vsd"][k], b["vsd"].get(k, []))]
        print(f"{pad}  |dAR| max {max(abs(s[k] - b['scores'][k]) for k, _ in SCORE_KEYS):.2e}; per-target |dVSD| "
              f"max {max(d, default=float('nan')):.2e}, mean {np.mean(d) if d else float('nan'):.2e} over "
              f"{len(p['vsd'])} targets x 10 taus; time bop_toolkit / partpose {b['time_s'] / p['time_s']:.1f}x "
              f"(bop_toolkit's error calculation alone / partpose {b['errors_s'] / p['time_s']:.1f}x)")


def bench(args) -> int:
    from partpose.data.results import write_results_csv

    src = args.dataset
    targets = json.loads((src / "test_targets_bop19.json").read_text())
    other = next(c for c in ("bop_toolkit", "geometric") if c != args.convention)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = make_layout(src, tmp / "data", targets, zero_depth=True)
        csv = tmp / "perturbed_lmo-test.csv"
        if args.csv:
            csv.symlink_to(args.csv.resolve())
        else:
            write_results_csv(csv, gt_rows(root, targets, lambda i: i % len(LEVELS), np.random.default_rng(0)))
        n_img = len({(t["scene_id"], t["im_id"]) for t in targets})
        print(f"{src}: {n_img} images, {len(targets)} targets, {len(has_depth_targets(src, targets))} of them on a "
              f"real depth frame; load {os.getloadavg()[0]:.2f} (1-min average) before the run")
        pp = run_partpose(root, [csv], vsd_pixel_convention=args.convention)
        bt = None
        if args.bop_toolkit:
            try:
                bt = run_bop_toolkit(args.bop_toolkit, args.bop_python, tmp / "data", [csv], tmp)
            except (OSError, RuntimeError) as e:  # no such Python, missing packages, no EGL, ...
                print(f"bop_toolkit could not run ({e}); partpose's numbers only")
        else:
            print("bop_toolkit not installed / not given (--bop-toolkit SRC --bop-python PY): partpose's numbers only")
        compare(pp, bt, f"partpose ({args.convention})")
        p = pp[csv.name]
        core = sum(v for k, v in p["timings"].items() if k in BOP19_TIMINGS)
        print(f"partpose: {1000 * p['time_s'] / n_img:.0f} ms / image in all; VSD + MSSD + MSPD errors {core:.2f} s"
              + (f" (bop_toolkit's error calculation / that: {bt[csv.name]['errors_s'] / core:.1f}x)" if bt else "")
              + "; per metric (s): " + ", ".join(f"{k} {v:.2f}" for k, v in
                                                 sorted(p["timings"].items(), key=lambda kv: -kv[1])))
        compare(run_partpose(root, [csv], vsd_pixel_convention=other), bt, f"partpose ({other})")
        print(f"load {os.getloadavg()[0]:.2f} (1-min average) after the run")
    return 0


def fixture(args) -> int:
    from partpose.data.results import format_results_csv, write_results_csv

    src = REPO / "examples" / "lmo_mini"
    targets = has_depth_targets(src, json.loads((src / "test_targets_bop19.json").read_text()))
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = make_layout(src, tmp / "data", targets, zero_depth=False)
        csvs, files = [], {}
        for lv in FIXTURE_LEVELS:
            csv = tmp / f"level{lv}_lmo-test.csv"
            rows = gt_rows(root, targets, lambda i, lv=lv: lv, rng)
            write_results_csv(csv, rows)
            csvs.append(csv)
            files[csv.name] = {"level": lv, "rot_deg": LEVELS[lv][0], "trans_mm": LEVELS[lv][1],
                               "csv": format_results_csv(rows)}
        bt = run_bop_toolkit(args.bop_toolkit, args.bop_python, tmp / "data", csvs, tmp)
        pp = run_partpose(root, csvs, vsd_pixel_convention="bop_toolkit")
        geo = run_partpose(root, csvs, vsd_pixel_convention="geometric")
        compare(pp, bt)
    rev = subprocess.run(["git", "-C", str(args.bop_toolkit), "rev-parse", "HEAD"], capture_output=True, text=True)
    commit = args.bop_toolkit_commit or (rev.stdout.strip() if rev.returncode == 0 else None)
    for name, f in files.items():
        b = bt[name]
        f["bop_toolkit"] = {"scores": b["scores"],
                            "vsd": [{"im_id": k[0], "obj_id": k[1], "vsd": v} for k, v in sorted(b["vsd"].items())]}
        f["partpose_geometric_scores"] = geo[name]["scores"]
    doc = {"what": "bop_toolkit eval_bop19_pose.py (vispy renderer, 1 worker, visib_gt_min -1) on examples/lmo_mini "
                   "scene 2 image 3 (real depth), one estimate per part moved by LEVELS[level] of "
                   "benchmarks/bench_eval.py",
           "command": "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_eval.py " + " ".join(
               shlex.quote(a) for a in sys.argv[1:]),
           "bop_toolkit_commit": commit,
           "targets": targets, "files": files}
    args.fixture.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.fixture}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--csv", type=Path, help="results CSV to score (default: GT poses with perturbations)")
    ap.add_argument("--bop-toolkit", type=Path, help="bop_toolkit source folder (with scripts/eval_bop19_pose.py)")
    ap.add_argument("--bop-python", type=Path, default=Path(sys.executable),
                    help="Python of an environment with bop_toolkit's requirements")
    ap.add_argument("--bop-toolkit-commit", help="commit of that source, recorded in the fixture (else git's)")
    ap.add_argument("--convention", default="bop_toolkit", choices=["bop_toolkit", "geometric"],
                    help="partpose's VSD pixel convention")
    ap.add_argument("--fixture", type=Path, help="write the bop_toolkit regression fixture JSON here and stop")
    args = ap.parse_args(argv)
    if args.bop_toolkit and not (args.bop_toolkit / "scripts" / "eval_bop19_pose.py").exists():
        ap.error(f"{args.bop_toolkit}: no scripts/eval_bop19_pose.py there")
    if args.fixture:
        if not args.bop_toolkit:
            ap.error("--fixture needs --bop-toolkit and --bop-python")
        return fixture(args)
    if not (args.dataset / "test_targets_bop19.json").exists():
        ap.error(f"{args.dataset}: no test_targets_bop19.json (pass --dataset)")
    return bench(args)


if __name__ == "__main__":
    sys.exit(main())
