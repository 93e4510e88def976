import json

import numpy as np
import pytest
import torch

from partpose.models import PRESETS
from partpose.models.dense import DENSE_PRESETS
from partpose.train.fixture import make_fixture


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("fx")
    make_fixture(root, n_images=3, split="train_synth")
    return root


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_trains_two_steps(preset, fixture_root, tmp_path):
    from partpose.train.loop import TrainConfig, train

    out = tmp_path / "run"
    res = train(TrainConfig(data=fixture_root, out=out, preset=preset, batch_size=2, max_images=4, num_workers=0,
                            dev_every_images=0, progress=False, warmup_images=1,
                            overrides={"crop_size": (64, 64), "input_scale": 0.8}))
    assert res["step"] == 2 and np.isfinite(res["last"]["loss"])
    assert (out / "last.pt").exists() and (out / "weights_last.pt").exists()
    recs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if r["kind"] == "train"] == [1, 2]


def _assert_same_state(a: dict, b: dict):
    """Model tensors and AdamW state (step, exp_avg, exp_avg_sq per parameter; param-group settings) equal."""
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    sa, sb = a["opt"]["state"], b["opt"]["state"]
    assert sa.keys() == sb.keys() and len(sa) > 0
    for i in sa:
        assert sa[i].keys() == sb[i].keys() == {"step", "exp_avg", "exp_avg_sq"}
        for k in sa[i]:
            assert torch.equal(sa[i][k], sb[i][k]), (i, k)
    assert a["opt"]["param_groups"] == b["opt"]["param_groups"]


def test_resume_restores_weights_and_optimizer(fixture_root, tmp_path):
    """A resumed run starts from the saved weights and AdamW moments, not from a fresh model: resuming with no
    step left re-saves exactly what was loaded; continuing adds steps to the saved AdamW step count."""
    import shutil

    from partpose.train.loop import TrainConfig, lr_at, train

    cfg = dict(data=fixture_root, preset="lite0", batch_size=2, num_workers=0, dev_every_images=0, progress=False,
               warmup_images=1, overrides={"crop_size": (64, 64)})
    train(TrainConfig(out=tmp_path / "fresh", max_images=0, **cfg))  # no step: the initial model
    fresh = torch.load(tmp_path / "fresh" / "last.pt", weights_only=False)
    train(TrainConfig(out=tmp_path / "r", max_images=2, **cfg))  # one step
    saved = torch.load(tmp_path / "r" / "last.pt", weights_only=False)
    assert saved["step"] == 1 and saved["images_seen"] == 2 and not fresh["opt"]["state"]
    changed = [k for k in saved["model"] if saved["model"][k].is_floating_point()
               and not torch.equal(saved["model"][k], fresh["model"][k])]
    assert len(changed) > 100  # the step moved the weights: a resume from a fresh model would be seen

    shutil.copytree(tmp_path / "r", tmp_path / "r2")
    res = train(TrainConfig(out=tmp_path / "r2", max_images=2, **cfg))  # resume, nothing left to do
    assert res["step"] == 1 and res["images_seen"] == 2
    _assert_same_state(saved, torch.load(tmp_path / "r2" / "last.pt", weights_only=False))

    res = train(TrainConfig(out=tmp_path / "r", max_images=6, **cfg))  # resume and take two more steps
    assert res["images_seen"] == 6 and res["step"] == 3
    cont = torch.load(tmp_path / "r" / "last.pt", weights_only=False)
    assert {float(st["step"]) for st in cont["opt"]["state"].values()} == {3.0}  # 2 if AdamW restarted
    recs = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    train_recs = [r for r in recs if r["kind"] == "train"]
    assert [r["step"] for r in train_recs] == [1, 2]  # steps 1 and 2 are logged, step 3 is not (every 10th)
    # the LR schedule continues from the saved image count (2), not from 0
    assert train_recs[1]["images_seen"] == 4
    assert train_recs[1]["lr"] == pytest.approx(lr_at(2, TrainConfig(out=tmp_path / "r", max_images=6, **cfg)))
    assert train_recs[1]["lr"] != pytest.approx(lr_at(0, TrainConfig(out=tmp_path / "r", max_images=6, **cfg)))


def test_targets_point_at_projected_keypoints(fixture_root):
    """Without augmentation, voting on the target vectors gives the keypoints projected with the GT pose."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.estimators.coarse.voting import ransac_vote
    from partpose.geometry.camera import project_points
    from partpose.train.data import AugmentConfig, KeypointTrainSet

    cat = Catalog.from_dir(fixture_root / "models")
    kps = {o: cat[o].keypoints for o in cat.obj_ids}
    ds = KeypointTrainSet(fixture_root, cat.obj_ids, kps, 1.0, (160, 128), out_stride=4,
                          augment=AugmentConfig(enabled=False, object_centred=0.0))
    ds.items = [(0, 0)]
    s = ds[0]
    bop = BopDataset(fixture_root, "train_synth")
    cam = bop.camera(0, 0)
    # crop centre is random without augmentation disabled for it: recover the map from the labels instead
    for g in bop.gt(0, 0):
        c = ds.cls_of[g.obj_id]
        ys, xs = np.nonzero(s["labels"] == c)
        assert len(xs) > 5
        pix = torch.tensor(np.stack([xs, ys], 1), dtype=torch.float32)
        d = torch.tensor(s["vectors"][:, :, ys, xs]).permute(0, 2, 1)
        r = ransac_vote(pix, d)
        uv = project_points(kps[g.obj_id], g.cam_from_obj, cam)
        # output coords -> full-res (scale 1, stride 4), up to the unknown crop shift: compare differences
        full = (r.mean.numpy() + 0.5) * 4 - 0.5
        delta = full - uv
        assert np.allclose(delta, delta.mean(0), atol=1.0)


@pytest.mark.slow
def test_ddp_two_cpu_processes(fixture_root, tmp_path):
    """torchrun --nproc_per_node 2 (gloo on CPU): both ranks step together, rank 0 writes the run."""
    import subprocess
    import sys
    from pathlib import Path

    torchrun = Path(sys.executable).parent / "torchrun"
    if not torchrun.exists():
        pytest.skip("torchrun not installed")
    out = tmp_path / "ddp"
    r = subprocess.run([str(torchrun), "--nproc_per_node", "2", "-m", "partpose.cli.main", "train", "--data",
                        str(fixture_root), "--out", str(out), "--max-images", "8", "--batch-size", "2", "--crop",
                        "64", "64", "--workers", "0", "--dev-every-images", "0", "--no-progress"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["images_seen"] for x in recs if x["kind"] == "train"] == [4, 8]
    assert torch.load(out / "last.pt", weights_only=False)["images_seen"] == 8


@pytest.mark.parametrize("preset", sorted(DENSE_PRESETS))
def test_every_dense_preset_trains_two_steps(preset, fixture_root, tmp_path):
    from partpose.train.loop import TrainConfig, train

    out = tmp_path / "run"
    res = train(TrainConfig(data=fixture_root, out=out, preset=preset, batch_size=2, max_images=4, num_workers=0,
                            dev_every_images=0, progress=False, warmup_images=1,
                            overrides={"input_size": 64, "pretrained": False}))
    assert res["step"] == 2 and np.isfinite(res["last"]["loss"])
    from partpose.models.dense import load_dense_weights

    model, payload = load_dense_weights(out / "weights_last.pt")
    assert payload["extra"]["preset"] == preset and model.config.input_size == 64
    # resuming a dense run with a keypoint preset is refused with a clear message
    from partpose.errors import InputError

    with pytest.raises(InputError, match="dense checkpoint"):
        train(TrainConfig(data=fixture_root, out=out, preset="lite0", batch_size=2, max_images=6, num_workers=0,
                          dev_every_images=0, progress=False))


def test_dense_occlusion_losses_switch_on_after_half(fixture_root):
    """Seed 003: L_mi-2D + L_mc-3D join the loss after occ_start (0.5) of training, only in the occlusion presets."""
    from partpose.data.catalog import Catalog
    from partpose.models.dense import DenseCorrNet, dense_losses, get_dense_preset, object_table
    from partpose.train.data import AugmentConfig, collate
    from partpose.train.dense_data import DenseTrainSet

    cat = Catalog.from_dir(fixture_root / "models")
    torch.manual_seed(0)
    for preset, expect_on in (("dense_lite0", True), ("dense_lite0_noocc", False)):
        cfg = get_dense_preset(preset).replace(pretrained=False, input_size=64)
        ds = DenseTrainSet(fixture_root, cat, cfg, augment=AugmentConfig(enabled=False), min_visible_px=1)
        batch = collate([ds[i] for i in range(2)])
        batch["mask_vis"][:, :, :8] = 0  # hide the left half: those amodal cells are invisible
        model = DenseCorrNet(cfg, cat.obj_ids, object_table(cat, cfg))
        out = model(batch["image"].float(), batch["obj_idx"], batch["box"], batch["K"])
        early = dense_losses(model, out, batch, progress=0.49)
        late = dense_losses(model, out, batch, progress=0.5)
        assert float(early["mi2d"]) == 0 and float(early["mc3d"]) == 0
        assert (float(late["mi2d"]) > 0 and float(late["mc3d"]) > 0) == expect_on
        extra = float((late["loss"] - early["loss"]).detach())
        assert extra == pytest.approx(float(late["mi2d"] + late["mc3d"]) if expect_on else 0.0, rel=1e-5, abs=1e-6)


def test_detector_trains_and_continues_from_exported_weights(fixture_root, tmp_path):
    """The detector preset trains two steps; a new run started from its exported weights begins with exactly them."""
    from partpose.models.detector import load_detector_weights
    from partpose.train.loop import TrainConfig, train

    cfg = dict(data=fixture_root, preset="det_lite0", batch_size=2, max_images=4, num_workers=0, dev_every_images=0,
               progress=False, warmup_images=1, crops_per_image=1, overrides={"pretrained": False})
    res = train(TrainConfig(out=tmp_path / "a", **cfg))
    assert res["step"] == 2 and np.isfinite(res["last"]["loss"])
    first = load_detector_weights(tmp_path / "a" / "weights_last.pt")
    train(TrainConfig(out=tmp_path / "b", **{**cfg, "max_images": 0}, init_weights=tmp_path / "a" / "weights_last.pt"))
    again = load_detector_weights(tmp_path / "b" / "weights_last.pt")
    sa, sb = first.state_dict(), again.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
