"""`realism apply` keeps labels byte-identical and sizes unchanged; training checkpoints and resumes."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from partpose.data.io import read_image, write_image_atomic
from partpose.errors import InputError
from partpose.realism.networks import ResnetGenerator, init_weights
from partpose.realism.translate import apply_dataset, geometry_check, translate_image


def _tiny_bop(root: Path) -> Path:
    """2 scenes, 2 images each (one png, one jpg, odd sizes), masks, depth, labels, a model file."""
    rng = np.random.default_rng(0)
    shared = root.parent / "shared_models"  # models/ as a symlink, as the paste datasets have it
    shared.mkdir(parents=True)
    (shared / "models_info.json").write_text('{"1": {"diameter": 10.0}}')
    root.mkdir(parents=True)
    (root / "models").symlink_to(shared, target_is_directory=True)
    for scene, (h, w) in ((0, (50, 70)), (1, (64, 64))):
        sd = root / "train_synth" / f"{scene:06d}"
        gt, cam, info = {}, {}, {}
        for im_id, ext in ((0, ".png"), (1, ".jpg")):
            img = np.full((h, w, 3), 60, np.uint8)
            img[10:30, 15:40] = (200, 150, 90)
            write_image_atomic(sd / "rgb" / f"{im_id:06d}{ext}", np.clip(img + rng.integers(0, 9, img.shape), 0, 255).astype(np.uint8))
            mask = np.zeros((h, w), np.uint8)
            mask[10:30, 15:40] = 255
            write_image_atomic(sd / "mask_visib" / f"{im_id:06d}_000000.png", mask)
            write_image_atomic(sd / "mask" / f"{im_id:06d}_000000.png", mask)
            write_image_atomic(sd / "depth" / f"{im_id:06d}.png", np.full((h, w), 700, np.uint16))
            gt[str(im_id)] = [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 700]}]
            cam[str(im_id)] = {"cam_K": [500, 0, w / 2, 0, 500, h / 2, 0, 0, 1], "depth_scale": 1.0}
            info[str(im_id)] = [{"bbox_visib": [15, 10, 25, 20], "visib_fract": 1.0}]
        for name, d in (("scene_gt.json", gt), ("scene_camera.json", cam), ("scene_gt_info.json", info)):
            (sd / name).write_text(json.dumps(d))
    return root


def test_apply_keeps_labels_byte_identical_and_sizes(tmp_path):
    data = _tiny_bop(tmp_path / "data")
    g = ResnetGenerator(ngf=8, blocks=1, attention=True)
    init_weights(g)
    out = tmp_path / "out"
    rep = apply_dataset(g.eval(), data, out, progress=False)
    src = sorted(p.relative_to(data) for p in data.rglob("*") if p.is_file())  # rglob does not enter models/
    assert len(src) == 2 * (2 * 4 + 3) and rep["images_translated"] == 4
    assert (out / "models").is_symlink() and rep["symlinks_kept"] == ["models"]
    src.append(Path("models") / "models_info.json")
    for rel in src:
        a, b = data / rel, out / rel
        assert b.is_file(), rel
        if rel.parts[-2] == "rgb":
            ia, ib = read_image(a), read_image(b)
            assert ia.shape == ib.shape and ia.dtype == ib.dtype
            assert np.abs(ia.astype(int) - ib.astype(int)).mean() > 5  # it was translated
        else:
            assert a.read_bytes() == b.read_bytes(), rel
    assert (out / "realism_apply.json").is_file()
    with pytest.raises(InputError, match="not empty"):
        apply_dataset(g, data, out, progress=False)
    only1 = apply_dataset(g, data, tmp_path / "only1", scenes=[1], progress=False)
    assert only1["images_translated"] == 2 and not (tmp_path / "only1" / "train_synth" / "000000").exists()


def test_apply_enters_symlinked_scenes_of_a_union_dataset(tmp_path):
    """det_union's scenes are symlinks to other datasets' scenes: their images are translated, written as real
    folders (the sources stay untouched); the models/ link stays a link."""
    data = _tiny_bop(tmp_path / "data")
    union = tmp_path / "union"
    (union / "train_synth").mkdir(parents=True)
    (union / "models").symlink_to(data / "models", target_is_directory=True)
    (union / "train_synth" / "000005").symlink_to(data / "train_synth" / "000001", target_is_directory=True)
    g = ResnetGenerator(ngf=8, blocks=1, attention=False)
    init_weights(g)
    before = (data / "train_synth" / "000001" / "rgb" / "000000.png").read_bytes()
    rep = apply_dataset(g.eval(), union, tmp_path / "out", progress=False)
    sd = tmp_path / "out" / "train_synth" / "000005"
    assert rep["images_translated"] == 2 and rep["symlinks_kept"] == ["models"]
    assert not sd.is_symlink() and (sd / "rgb").is_dir()
    assert (sd / "scene_gt.json").read_bytes() == (data / "train_synth" / "000001" / "scene_gt.json").read_bytes()
    assert (sd / "rgb" / "000000.png").read_bytes() != before
    assert (data / "train_synth" / "000001" / "rgb" / "000000.png").read_bytes() == before


def test_geometry_check_identity_and_shift():
    im = np.full((64, 80, 3), 40, np.uint8)
    im[20:44, 30:60] = 220
    mask = np.zeros((64, 80), bool)
    mask[20:44, 30:60] = True
    same = geometry_check(im, im, [mask])
    assert same["shift_px"] < 0.05 and same["edge_ratio_after"] == pytest.approx(same["edge_ratio_before"])
    moved = geometry_check(im, np.roll(im, 3, axis=1), [mask])
    assert moved["shift_px"] == pytest.approx(3.0, abs=0.3)
    assert moved["edge_ratio_after"] < 0.6 * same["edge_ratio_before"]  # the vertical edges left the mask


def test_translate_image_identity_roundtrip_odd_size():
    im = np.random.default_rng(1).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    out = translate_image(nn.Identity(), im)
    assert out.shape == im.shape and np.abs(out.astype(int) - im.astype(int)).max() <= 1


def test_train_checkpoints_and_resumes(tmp_path):
    from partpose.realism.trainer import Trainer, TrainSettings, load_generator

    rng = np.random.default_rng(0)
    synth = [rng.integers(0, 256, (48, 56, 3), dtype=np.uint8) for _ in range(3)]
    real = [rng.integers(0, 256, (40, 48, 3), dtype=np.uint8) for _ in range(2)]
    s = TrainSettings(preset="seed000", minutes=0.01, patch_px=32, batch=1, ngf=4, blocks=1, ndf=4)
    run = tmp_path / "run"
    first = Trainer(s, synth, [[(5, 5, 10, 10)]] * 3, real, run).fit(progress=False)
    assert first["steps"] >= 1 and first["elapsed_s"] >= 0.6 * 0.9
    for name in ("checkpoint.pt", "generator.pt", "samples.png", "run.json", "log.jsonl"):
        assert (run / name).is_file(), name
    sheet = read_image(run / "samples.png")
    assert sheet.shape == (6 * 40, 4 * 40, 3)  # 6 rows x 4 samples of min(2 * 32, 40) px
    t2 = Trainer(TrainSettings(**{**s.__dict__, "minutes": 0.02}), synth, [[]] * 3, real, run)
    assert t2.step == first["steps"]
    second = t2.fit(progress=False)
    assert second["steps"] > first["steps"] and second["elapsed_s"] >= 1.2 * 0.9
    g, s2 = load_generator(run)
    assert s2.preset == "seed000" and g(torch.zeros(1, 3, 32, 32)).shape == (1, 3, 32, 32)
    with pytest.raises(InputError, match="preset"):
        Trainer(TrainSettings(**{**s.__dict__, "preset": "cyclegan"}), synth, [[]] * 3, real, run)


def test_cli_parses_subverbs_and_rejects_bad_input(tmp_path):
    from partpose.cli.main import main

    with pytest.raises(SystemExit):
        main(["realism", "train", "--synthetic", "x", "--real", "y", "--out", "z", "--preset", "pix2pix"])
    assert main(["realism", "apply", "--run", str(tmp_path / "missing"), "--data", str(tmp_path),
                 "--out", str(tmp_path / "o")]) == 2
