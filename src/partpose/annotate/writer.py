"""Write the annotated sequence as a BOP dataset: ``models/`` (the parts annotated), ``camera.json``,
``test/000001/{rgb,depth,mask,mask_visib}/``, ``scene_gt.json``, ``scene_camera.json`` (with ``cam_R_w2c`` /
``cam_t_w2c``: world = board frame), ``scene_gt_info.json`` (bop_toolkit ``calc_gt_info``, via
``synth.annotate``), ``test_targets_bop19.json`` (parts with ``visib_fract >= 0.1``) and ``annotate.json``.

Everything is written into a hidden folder beside ``out`` and moved into place at the end: a failed run leaves
no half-written dataset.
"""

from __future__ import annotations

import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from partpose.errors import InputError
from partpose.geometry.pose import Pose

SCENE_ID = 1
TARGET_VISIB_MIN = 0.1


def check_out(out: Path) -> None:
    """``out`` must not exist (or be an empty folder): annotate never overwrites a dataset."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out}: already exists and is not empty; remove it or choose another --out")


@contextmanager
def staged(out: Path):
    """Yield a temporary folder beside ``out``; on success it becomes ``out``, on failure it is removed."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        out.rmdir()  # empty (check_out)
    os.replace(tmp, out)


def copy_models(models_dir: Path, obj_ids, catalog, dst: Path) -> None:
    """The mesh files of ``obj_ids`` (named ``obj_NNNNNN.<ext>``) and their ``models_info.json``."""
    from partpose.data.io import write_json_atomic

    dst.mkdir(parents=True, exist_ok=True)
    want = {int(o) for o in obj_ids}
    for p in sorted(Path(models_dir).iterdir()):
        m = re.findall(r"(\d+)", p.stem)
        if p.suffix.lower() in (".ply", ".obj", ".stl", ".off") and m and int(m[-1]) in want:
            shutil.copyfile(p, dst / f"obj_{int(m[-1]):06d}{p.suffix.lower()}")
    write_json_atomic(dst / "models_info.json", {str(o): catalog.info(o) for o in sorted(want)})


def frame_masks(renderer, catalog, obj_ids, cam_from_objs: list[Pose], camera, depth=None):
    """Amodal + visible masks and gt_info entries of one frame (truncated parts: counted on an enlarged render)."""
    from partpose.synth.annotate import count, enlarged_camera, gt_info_entry, mask_bbox, touches_border

    inst = list(zip(obj_ids, cam_from_objs))
    out = renderer.render(inst, camera, rgb=False, depth=False, masks=True)
    infos = []
    for i, (oid, p) in enumerate(inst):
        amodal, visib = out.masks_amodal[i], out.masks_visib[i] & out.masks_amodal[i]
        if touches_border(amodal):
            big, x0, y0 = enlarged_camera(camera, p.apply(catalog[oid].vertices))
            full = renderer.render([(oid, p)], big, rgb=False, depth=False, masks=True).masks_amodal[0]
            infos.append(gt_info_entry(amodal, visib, depth, count(full), mask_bbox(full, x0, y0)))
            continue
        infos.append(gt_info_entry(amodal, visib, depth))
    return out.masks_amodal, [v & a for v, a in zip(out.masks_visib, out.masks_amodal)], infos


def write_bop(tmp: Path, seq, frames_kept: list[int], cam_from_world: dict[int, Pose],
              world_from_obj: dict[int, Pose], catalog, models_dir: Path, meta: dict, progress=None) -> dict:
    """Write the dataset into ``tmp`` (see the module docstring). Returns per-frame mask statistics."""
    from partpose.data.bop import BopSceneWriter
    from partpose.data.io import write_depth_atomic, write_image_atomic, write_json_atomic
    from partpose.render.renderer import Renderer

    obj_ids = list(world_from_obj)
    copy_models(models_dir, obj_ids, catalog, tmp / "models")
    cam = seq.camera
    write_json_atomic(tmp / "camera.json", {"cx": cam.cx, "cy": cam.cy, "fx": cam.fx, "fy": cam.fy,
                                            "width": cam.width, "height": cam.height,
                                            "depth_scale": seq.depth_scale})
    split = tmp / "test"
    sd = split / f"{SCENE_ID:06d}"
    w = BopSceneWriter(split, SCENE_ID)
    targets, visib_stats = [], {}
    with Renderer(cam.width, cam.height) as r:
        for o in obj_ids:
            r.add_model(catalog[o], o)
        for i in frames_kept:
            cw = cam_from_world[i]
            poses = [cw @ world_from_obj[o] for o in obj_ids]
            depth = seq.depth(i)
            amodal, visib, infos = frame_masks(r, catalog, obj_ids, poses, cam, depth)
            write_image_atomic(sd / "rgb" / f"{i:06d}.png", seq.rgb(i))
            if depth is not None:
                write_depth_atomic(sd / "depth" / f"{i:06d}.png", depth, seq.depth_scale)
            for k in range(len(obj_ids)):
                write_image_atomic(sd / "mask" / f"{i:06d}_{k:06d}.png", amodal[k].astype(np.uint8) * 255)
                write_image_atomic(sd / "mask_visib" / f"{i:06d}_{k:06d}.png", visib[k].astype(np.uint8) * 255)
            w.add_image(i, cam, list(zip(obj_ids, poses)), infos, depth_scale=seq.depth_scale)
            w.scene_camera[str(i)]["cam_R_w2c"] = [float(x) for x in cw.R.reshape(-1)]
            w.scene_camera[str(i)]["cam_t_w2c"] = [float(x) for x in cw.t]
            targets += [{"im_id": i, "inst_count": 1, "obj_id": int(o), "scene_id": SCENE_ID}
                        for o, inf in zip(obj_ids, infos) if inf["visib_fract"] >= TARGET_VISIB_MIN]
            visib_stats[i] = [float(inf["visib_fract"]) for inf in infos]
            if progress is not None:
                progress()
    w.flush()
    if not targets:
        raise InputError("no part is visible (visib_fract >= 0.1) in any frame kept; nothing to annotate")
    write_json_atomic(tmp / "test_targets_bop19.json", targets)
    write_json_atomic(tmp / "annotate.json", meta)
    return visib_stats
