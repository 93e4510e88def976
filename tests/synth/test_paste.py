"""Cut-and-paste augmentation: the updated GT pose renders onto the pasted mask; occlusion between pastes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose

W, H = 320, 240
K = np.array([[286.2, 0, 162.6], [0, 286.8, 121.0], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def ape_cat(lmo_root):
    from partpose.data.catalog import Catalog
    from partpose.render.renderer import Renderer

    cat = Catalog.from_dir(lmo_root / "models")
    r = Renderer(W, H)
    for o in (1, 6):
        r.add_model(cat[o])
    return cat, r




def _rot(rx, ry, rz):
    import cv2

    return cv2.Rodrigues(np.array([rx, ry, rz], np.float64).reshape(3, 1))[0]


def _crop(cat, r, obj_id, R, z, K_s=K):
    from partpose.synth.paste import crop_from_render, model_points

    cam = Camera(K_s, W, H)
    pose = Pose(R, [0.0, 0.0, z])
    out = r.render([(obj_id, pose)], cam, rgb=True, depth=True, masks=True)
    pts, ctr = model_points(cat[obj_id])
    c = crop_from_render(obj_id, out.rgb, out.masks_amodal[0], K_s, pose, out.depth, pts, ctr)
    assert c is not None
    return c


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_placement_is_exact_for_rotations_and_bounded_for_scale(ape_cat):
    from partpose.synth.paste import placement, scale_error_px

    cat, r = ape_cat
    c = _crop(cat, r, 1, _rot(0.3, -1.0, 0.4), 500.0)
    K_t = K * [[1.1], [1.1], [1]]  # another camera: still exact
    K_t[2] = [0, 0, 1]
    pl = placement(c, K_t, (30.0, 200.0), inplane_rad=1.3, scale=1.0)
    assert scale_error_px(c, K_t, pl) < 1e-6
    pl = placement(c, K_t, (30.0, 200.0), inplane_rad=1.3, scale=1.15)
    assert 0.0 < scale_error_px(c, K_t, pl) < 3.0  # perspective: not exact, bounded by sampling


@pytest.mark.parametrize("blend", ["none", "gaussian", "poisson"])
def test_pasted_mask_matches_fresh_render(ape_cat, blend):
    from partpose.synth.backgrounds import background
    from partpose.synth.paste import PasteConfig, paste

    cat, r = ape_cat
    cam = Camera(K, W, H)
    rng = np.random.default_rng(3)
    crops = [_crop(cat, r, 1, _rot(0.3, -1.0, 0.4), 450.0), _crop(cat, r, 6, _rot(2.0, 0.5, -0.7), 600.0),
             _crop(cat, r, 1, _rot(-1.2, 0.2, 2.4), 700.0)]
    cfg = PasteConfig(blends=(blend,), margin=0.2)
    res = paste(background(rng, W, H), crops, cam, rng, cfg)
    assert res.rgb.shape == (H, W, 3) and len(res.instances) == 3
    cover = np.zeros((H, W), bool)
    for (o, pose), m, v, info in zip(res.instances[::-1], res.masks_amodal[::-1], res.masks_visib[::-1],
                                     res.gt_info[::-1]):
        fresh = r.render_depth([(o, pose)], cam)
        fm = fresh > 0
        assert _iou(m, fm) >= 0.95, (o, _iou(m, fm))
        # visible = full minus the nearer pastes; counts consistent
        assert np.array_equal(v, m & ~cover)
        cover |= m
        assert info["px_count_visib"] == int(v.sum())
        assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
        both = v & fm & (res.depth > 0)
        if both.sum() > 20:
            assert np.median(np.abs(res.depth[both] - fresh[both])) < 2.0
    # the layers were drawn far to near
    z = [p.t[2] for _, p in res.instances]
    assert z == sorted(z, reverse=True)


def test_occlusion_updates_visib(ape_cat):
    from partpose.synth.paste import PasteConfig, paste, placement

    cat, r = ape_cat
    cam = Camera(K, W, H)
    a = _crop(cat, r, 6, _rot(2.0, 0.5, -0.7), 800.0)  # far, small
    b = _crop(cat, r, 1, _rot(0.3, -1.0, 0.4), 400.0)  # near, covers it partly
    pls = [placement(a, K, (160.0, 120.0)), placement(b, K, (175.0, 125.0))]
    res = paste(np.zeros((H, W, 3), np.uint8), [a, b], cam, np.random.default_rng(0), PasteConfig(blends=("none",)),
                placements=pls)
    far, near = res.gt_info
    assert near["visib_fract"] == 1.0
    assert 0.0 <= far["visib_fract"] < 0.9
    assert far["px_count_visib"] == int((res.masks_amodal[0] & ~res.masks_amodal[1]).sum())


def test_truncated_paste_counts_outside_pixels(ape_cat):
    from partpose.synth.paste import PasteConfig, paste, placement

    cat, r = ape_cat
    cam = Camera(K, W, H)
    a = _crop(cat, r, 1, _rot(0.3, -1.0, 0.4), 450.0)
    res = paste(np.zeros((H, W, 3), np.uint8), [a], cam, np.random.default_rng(0), PasteConfig(blends=("poisson",)),
                placements=[placement(a, K, (2.0, 120.0))])
    info = res.gt_info[0]
    assert info["bbox_obj"][0] < 0 and info["px_count_all"] > int(res.masks_amodal[0].sum()) > 0
    assert 0 < info["visib_fract"] < 1
    assert res.blends == ["gaussian"]  # poisson needs the crop inside the image


def test_real_crops_from_files(ape_cat, tmp_path):
    """Masked 'real' images (here a render saved as files) with a pose from another camera."""
    import cv2

    from partpose.synth.paste import PasteConfig, load_crops, paste

    cat, r = ape_cat
    K_s = K.copy()
    K_s[0, 0] *= 0.9
    K_s[1, 1] *= 0.9
    pose = Pose(_rot(0.5, 1.1, -0.3), [10.0, -5.0, 520.0])
    out = r.render([(6, pose)], Camera(K_s, W, H), rgb=True, depth=False, masks=True)
    cv2.imwrite(str(tmp_path / "im.png"), out.rgb[..., ::-1])
    cv2.imwrite(str(tmp_path / "im_mask.png"), out.masks_amodal[0].astype(np.uint8) * 255)
    (tmp_path / "crops.json").write_text(json.dumps([{
        "rgb": "im.png", "mask": "im_mask.png", "obj_id": 6, "cam_K": K_s.reshape(-1).tolist(),
        "cam_R_m2c": pose.R.reshape(-1).tolist(), "cam_t_m2c": pose.t.tolist()}]))
    crops = load_crops(tmp_path / "crops.json", cat)
    cam = Camera(K, W, H)
    res = paste(np.full((H, W, 3), 90, np.uint8), crops, cam, np.random.default_rng(5), PasteConfig(margin=0.25))
    o, p = res.instances[0]
    fm = r.render_depth([(o, p)], cam) > 0
    assert _iou(res.masks_amodal[0], fm) >= 0.95
    assert not res.depth.any()  # real crops carry no depth


def test_paste_scene_dataset(two_parts, tmp_path):
    """``--scene paste``: stored masks vs fresh renders of the stored GT poses; visib consistent; resumable."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.io import read_image
    from partpose.render.renderer import Renderer
    from partpose.synth.engine import SynthSettings, generate

    s = SynthSettings(scene="paste", width=W, height=H, images_per_scene=4, parts_per_scene=4, paste_bank=3,
                      render_faces=0, distance_mm=(450.0, 900.0))
    assert generate(two_parts, tmp_path, 3, s, progress=False).made == 3
    ds = BopDataset(tmp_path, "train_synth")
    cat = Catalog.from_dir(two_parts)
    r = Renderer(W, H)
    for o in cat.obj_ids:
        r.add_model(cat[o])
    ious = []
    for im in ds.image_ids(0):
        cam = ds.camera(0, im)
        for g in ds.gt(0, im):
            amodal = read_image(ds.mask_path(0, im, g.gt_index, visib=False), "unchanged") > 0
            visib = read_image(ds.mask_path(0, im, g.gt_index, visib=True), "unchanged") > 0
            assert not (visib & ~amodal).any()
            assert g.info["px_count_visib"] == int(visib.sum())
            if amodal.sum() < 50:
                continue
            fm = r.render_depth([(g.obj_id, g.cam_from_obj)], cam) > 0
            ious.append(_iou(amodal, fm))
    assert ious and min(ious) >= 0.95, ious
    assert generate(two_parts, tmp_path, 3, s, progress=False).made == 0


def test_render_copy_cache(two_parts, tmp_path):
    """Cached decimated copies are bit-identical to fresh ones; a changed mesh file misses the cache."""
    import shutil

    from partpose.synth.meshes import cached_render_copies

    fresh = cached_render_copies(two_parts, 800, cache=tmp_path / "c")
    assert len(list((tmp_path / "c").glob("*.npz"))) == 2
    hit = cached_render_copies(two_parts, 800, cache=tmp_path / "c")
    for a, b in zip(fresh, hit):
        assert a.obj_id == b.obj_id and a.info == b.info
        for k in ("vertices", "faces", "normals", "colors"):
            x, y = getattr(a, k), getattr(b, k)
            assert x.dtype == y.dtype and np.array_equal(x, y)
    d = tmp_path / "m"
    shutil.copytree(two_parts, d)
    with open(d / "obj_000001.ply", "ab") as f:
        f.write(b"\n")
    cached_render_copies(d, 800, cache=tmp_path / "c")
    assert len(list((tmp_path / "c").glob("*.npz"))) == 3
