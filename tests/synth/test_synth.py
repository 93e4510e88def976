"""Synthetic data engine: GT correctness against fresh renders, determinism, interruption + resume.

Kept small: 2 LM-O parts, tiny images, a handful of images per test.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from partpose.data.bop import BopDataset
from partpose.data.io import read_image

REPO = Path(__file__).resolve().parents[2]


def _settings(**kw):
    from partpose.synth.engine import SynthSettings

    base = dict(width=320, height=240, images_per_scene=4, distance_mm=(450.0, 900.0))
    base.update(kw)
    return SynthSettings(**base)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "contact_sheet.png"}


def _check_gt(root: Path, models_dir: Path, full_meshes: bool):
    from partpose.data.catalog import Catalog
    from partpose.render.renderer import Renderer

    ds = BopDataset(root, "train_synth")
    cat = Catalog.from_dir(models_dir)
    r = Renderer(320, 240)
    for o in cat.obj_ids:
        r.add_model(cat[o])
    n_checked = 0
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            cam = ds.camera(sid, im)
            depth = ds.depth(sid, im)
            for g in ds.gt(sid, im):
                amodal = read_image(ds.mask_path(sid, im, g.gt_index, visib=False), "unchanged") > 0
                visib = read_image(ds.mask_path(sid, im, g.gt_index, visib=True), "unchanged") > 0
                fresh = r.render_depth([(g.obj_id, g.cam_from_obj)], cam)
                fm = fresh > 0
                info = g.info
                # visible inside amodal; counts and visib_fract consistent with the masks
                assert not (visib & ~amodal).any()
                assert info["px_count_visib"] == int(visib.sum())
                assert info["px_count_all"] >= int(amodal.sum())
                assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / max(info["px_count_all"], 1))
                if amodal.sum() < 50:
                    continue
                iou = (amodal & fm).sum() / (amodal | fm).sum()
                assert iou >= (0.999 if full_meshes else 0.98), (sid, im, g.obj_id, iou)
                if not (amodal[0].any() or amodal[-1].any() or amodal[:, 0].any() or amodal[:, -1].any()):
                    assert info["px_count_all"] == int(amodal.sum())  # not truncated
                # depth: where the part is visible, the stored depth is the part's rendered depth
                v = visib & fm
                err = np.abs(depth[v] - fresh[v])
                if full_meshes:
                    assert err.max() <= 0.05 + 1e-3, err.max()  # depth_scale 0.1 mm rounding
                else:
                    assert np.median(err) < 0.5
                n_checked += 1
    assert n_checked > 0


@pytest.mark.parametrize("full_meshes", [True, False])
def test_gt_matches_fresh_render(two_parts, tmp_path, full_meshes):
    from partpose.synth.engine import generate

    rep = generate(two_parts, tmp_path, 4, _settings(render_faces=0 if full_meshes else 1500), progress=False)
    assert rep.made == 4
    _check_gt(tmp_path, two_parts, full_meshes)


def test_bin_scene_gt(two_parts, tmp_path):
    from partpose.synth.engine import generate

    s = _settings(scene="bin", views_per_scene=2, parts_per_scene=4, render_faces=0, distance_mm=(500.0, 900.0),
                  depth_noise=True, stereo_baseline_mm=50.0)
    rep = generate(two_parts, tmp_path, 2, s, progress=False)
    assert rep.made == 2
    _check_gt(tmp_path, two_parts, True)
    sd = tmp_path / "train_synth" / "000000"
    assert (sd / "rgb_right" / "000000.jpg").exists() and (sd / "depth_noisy" / "000000.png").exists()


def test_deterministic_and_resumable(two_parts, tmp_path):
    """Stopping after 3 images and resuming (with 2 workers) equals one uninterrupted run (1 worker)."""
    from partpose.synth.engine import generate

    s = _settings(width=96, height=72)
    a, b = tmp_path / "a", tmp_path / "b"
    generate(two_parts, a, 7, s, progress=False)
    rep = generate(two_parts, b, 7, s, progress=False, stop_after=3)
    assert rep.made == 3
    rep = generate(two_parts, b, 7, s, workers=2, progress=False)
    assert rep.skipped == 3 and rep.made == 4
    assert _files(a) == _files(b)
    assert generate(two_parts, b, 7, s, progress=False).made == 0


@pytest.mark.slow
def test_kill_and_restart(two_parts, tmp_path):
    """SIGKILL the CLI mid-run, restart it: same dataset as an uninterrupted run."""
    args = ["--models", str(two_parts), "--images", "10", "--images-per-scene", "4", "--width", "96",
            "--height", "72", "--no-sheet"]
    cmd = [sys.executable, "-m", "partpose.cli.main", "synth"]
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    a, b = tmp_path / "a", tmp_path / "b"
    subprocess.run(cmd + args + ["--out", str(a)], check=True, env=env, capture_output=True)
    p = subprocess.Popen(cmd + args + ["--out", str(b)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while time.time() - t0 < 120:
        if len(list(b.glob("train_synth/*/rgb/*.jpg"))) >= 3:
            break
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert len(list(b.glob("train_synth/*/rgb/*.jpg"))) < 10
    subprocess.run(cmd + args + ["--out", str(b)], check=True, env=env, capture_output=True)
    assert _files(a) == _files(b)


def test_settings_change_is_refused(two_parts, tmp_path):
    from partpose.errors import InputError
    from partpose.synth.engine import generate

    generate(two_parts, tmp_path, 1, _settings(width=64, height=48), progress=False)
    with pytest.raises(InputError, match="other settings"):
        generate(two_parts, tmp_path, 1, _settings(width=64, height=48, seed=5), progress=False)


def test_occlusion_histogram_and_sheet(two_parts, tmp_path):
    from partpose.synth.engine import generate
    from partpose.synth.report import contact_sheet, occlusion_histogram

    generate(two_parts, tmp_path, 2, _settings(width=96, height=72), progress=False)
    assert "occlusion of 4 instances" in occlusion_histogram(tmp_path)
    assert contact_sheet(tmp_path).exists()
