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
from partpose.data.io import read_image, read_json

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
    _check_stereo(tmp_path, 50.0)
    _check_noisy_depth(tmp_path)


def _gray(path: Path) -> np.ndarray:
    return read_image(path, "color").astype(np.float32).mean(axis=2)


def _warp_error(left: np.ndarray, right: np.ndarray, z: np.ndarray, fx_b: float, scale: float) -> float:
    """Median |left - right warped by scale * fx * b / z| over the pixels with depth, both normalised to zero
    mean and unit variance (left and right get independent exposure and white balance)."""
    from scipy.ndimage import map_coordinates

    v, u = np.nonzero(z > 0)
    ur = u - scale * fx_b / z[v, u]
    ok = (ur >= 0) & (ur <= right.shape[1] - 1)
    a = left[v[ok], u[ok]]
    b = map_coordinates(right, [v[ok], ur[ok]], order=1)
    return float(np.median(np.abs((a - a.mean()) / a.std() - (b - b.mean()) / b.std())))


def _check_stereo(root: Path, baseline_mm: float):
    """rgb_right is the view of a camera at +baseline along x (rectified pair): warping it into the left image
    with the disparity fx * b / z of the clean depth matches the left image best at exactly that disparity (a
    scan of the disparity scale over 0.8..1.2 finds 1.00 +- 0.02; no shift is much worse)."""
    ds = BopDataset(root, "train_synth")
    sd = root / "train_synth" / "000000"
    for im in ds.image_ids(0):
        assert read_json(sd / "scene_camera.json")[str(im)]["stereo_baseline_mm"] == baseline_mm
        z = ds.depth(0, im)
        fx_b = ds.camera(0, im).K[0, 0] * baseline_mm
        left, right = _gray(sd / "rgb" / f"{im:06d}.jpg"), _gray(sd / "rgb_right" / f"{im:06d}.jpg")
        scales = np.round(np.arange(0.8, 1.201, 0.01), 2)
        errs = [_warp_error(left, right, z, fx_b, s) for s in scales]
        assert abs(scales[int(np.argmin(errs))] - 1.0) <= 0.02, (im, dict(zip(scales, errs)))
        assert _warp_error(left, right, z, fx_b, 1.0) < 0.9 * _warp_error(left, right, z, fx_b, 0.0)


def _check_noisy_depth(root: Path):
    """depth_noisy - depth per 100 mm depth bin: mean ~0 and the std of the sensor model in
    ``partpose.synth.randomize.sensor_depth``: axial sigma 1.2 mm + 1.9 mm (z/m - 0.4)^2 (Nguyen et al.,
    "Modeling Kinect sensor noise for improved 3D reconstruction and tracking") plus the 1/8 px disparity
    quantisation of a 575 px x 75 mm sensor (uniform, step z^2 / (8 fb)); dropouts only remove pixels."""
    ds = BopDataset(root, "train_synth")
    sd = root / "train_synth" / "000000"
    fb = 575.0 * 75.0
    n_bins = 0
    for im in ds.image_ids(0):
        z = ds.depth(0, im)
        zn = read_image(sd / "depth_noisy" / f"{im:06d}.png", "unchanged").astype(np.float32) * 0.1  # depth_scale
        assert not ((z == 0) & (zn > 0)).any()  # no depth invented on the background
        valid = (z > 0) & (zn > 0)
        assert 0.02 < 1 - valid.sum() / (z > 0).sum() < 0.5  # edges and blobs dropped, most pixels kept
        err, zz = (zn - z)[valid], z[valid]
        for lo in range(200, 4000, 100):
            m = (zz >= lo) & (zz < lo + 100)
            if m.sum() < 2000:
                continue
            sigma = 1.2 + 1.9 * (zz[m] * 1e-3 - 0.4) ** 2
            step = zz[m] ** 2 / (8.0 * fb)
            expect = np.sqrt(np.mean(sigma**2 + step**2 / 12.0))
            assert abs(err[m].mean()) < 0.1, (im, lo, err[m].mean())
            assert err[m].std() == pytest.approx(expect, rel=0.04), (im, lo)
            n_bins += 1
    assert n_bins >= 3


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
    infos = read_json(tmp_path / "train_synth" / "000000" / "scene_gt_info.json")
    occ = [1 - e["visib_fract"] for k in sorted(infos, key=int) for e in infos[k]]
    hist = occlusion_histogram(tmp_path)
    assert hist.startswith(f"occlusion of {len(occ)} instances (1 - visib_fract): mean {np.mean(occ):.2f}")
    counts = [int(line.split()[-2] if line.split()[-1].startswith("#") else line.split()[-1])
              for line in hist.splitlines()[1:]]
    assert counts == np.histogram(occ, bins=10, range=(0, 1))[0].tolist()
    sheet = read_image(contact_sheet(tmp_path), "color")
    assert sheet.shape == (240, 6 * 320, 3)  # 2 tiles of 320x240 in a row of 6; the rest black
    assert sheet[:, :640].any() and not sheet[:, 640:].any()
