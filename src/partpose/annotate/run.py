"""The whole annotation run: sequence -> board poses + bundle adjustment -> (depth) TSDF fusion + CAD
registration, or (RGB only) visual hull + multi-view silhouette alignment -> BOP dataset + report.
Every step's time is kept (``timings``, s) for the benchmark."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from partpose.annotate.align import AlignConfig, align_depth, read_pairs
from partpose.annotate.fusion import FusionConfig
from partpose.annotate.multiview import MultiViewConfig
from partpose.annotate.poses import PoseConfig
from partpose.errors import InputError
from partpose.geometry.pose import Pose


@dataclass(frozen=True)
class AnnotateSettings:
    poses: PoseConfig = PoseConfig()
    fusion: FusionConfig = FusionConfig()
    align: AlignConfig = AlignConfig()
    multiview: MultiViewConfig = MultiViewConfig()
    use_depth: bool = True  # False: the RGB multi-view path even when depth/ exists
    report: bool = True
    overlays: int = 4  # frames with model overlays in the report


@dataclass
class AnnotateResult:
    out: Path
    mode: str  # "depth" or "multiview"
    poses: object  # poses.PoseResult
    world_from_obj: dict[int, Pose]
    alignment: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)  # step -> s
    n_frames: int = 0

    @property
    def cam_from_world(self) -> dict[int, Pose]:
        return {i: f.cam_from_world for i, f in enumerate(self.poses.frames) if not f.dropped}


class _Bar:
    """tqdm on stderr, one per step."""

    def __init__(self, total: int, desc: str, quiet: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, disable=quiet, leave=False)

    def __call__(self):
        self.bar.update(1)

    def close(self):
        self.bar.close()


def annotate(sequence_dir, models_dir, obj_ids, out, settings: AnnotateSettings = AnnotateSettings(),
             pairs_path=None, quiet: bool = False) -> AnnotateResult:
    """Annotate ``sequence_dir`` with the parts ``obj_ids`` of ``models_dir`` into the BOP dataset ``out``."""
    from partpose.annotate.poses import detect_all, estimate_poses
    from partpose.annotate.sequence import load_sequence
    from partpose.annotate.writer import check_out, staged, write_bop
    from partpose.data.catalog import Catalog, check_units

    t = {}
    t0 = time.perf_counter()
    out = Path(out)
    check_out(out)
    seq = load_sequence(sequence_dir, use_depth=settings.use_depth)
    catalog = Catalog.from_dir(models_dir)
    obj_ids = [int(o) for o in obj_ids]
    if not obj_ids:
        raise InputError("--obj-ids: give at least one object id")
    if len(set(obj_ids)) != len(obj_ids):
        raise InputError(f"--obj-ids: each part once (one instance per object), got {obj_ids}")
    for o in obj_ids:
        if o not in catalog:
            raise InputError(f"{models_dir}: no model for obj_id {o} (it has {catalog.obj_ids})")
        try:
            check_units(catalog[o].diameter, "mm", name=f"{models_dir}: obj_id {o}")
        except InputError as e:  # the dataset's models/ are copies of these files: they must be mm (BOP)
            raise InputError(f"{str(e).split(' It looks like')[0]} The models must be in mm (BOP): scale the "
                             "model files by 1000 if they are in metres.") from None
    pairs = read_pairs(pairs_path) if pairs_path is not None else None
    t["load"] = time.perf_counter() - t0
    n = len(seq)

    t0 = time.perf_counter()
    bar = _Bar(n, "detect board", quiet)
    images = [seq.rgb(i) for i in range(n)]
    dets = detect_all(images, seq.board, seq.camera, seq.names, settings.poses, progress=bar)
    bar.close()
    t["detect"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pres = estimate_poses(dets, seq.names, seq.board, seq.camera, settings.poses, images, seq.board_path)
    t["bundle_adjustment"] = time.perf_counter() - t0
    kept = pres.kept
    cw = {i: pres.frames[i].cam_from_world for i in kept}
    if seq.has_depth:
        _check_depth_units(seq, dets, cw)
        mode = "depth"
        world_from_obj, extra, fused = _depth_path(seq, images, kept, cw, catalog, obj_ids, settings, pairs, t,
                                                   quiet)
    else:
        mode = "multiview"
        world_from_obj, extra, fused = _multiview_path(seq, images, kept, cw, catalog, obj_ids, settings, pairs,
                                                       t, quiet)
    meta = {"mode": mode, "sequence": str(Path(sequence_dir).resolve()), "obj_ids": obj_ids,
            "world_from_obj": {str(o): p.to_list16() for o, p in world_from_obj.items()},
            "frames": [{"name": f.name, "im_id": i, "n_corners": f.n_corners, "rms_pnp_px": f.rms_pnp_px,
                        "rms_px": f.rms_px, "dropped": f.dropped} for i, f in enumerate(pres.frames)],
            "bundle_adjustment": pres.ba_cost, "alignment": extra}
    t0 = time.perf_counter()
    bar = _Bar(len(kept), "write BOP", quiet)
    with staged(out) as tmp:
        visib = write_bop(tmp, seq, kept, cw, world_from_obj, catalog, Path(models_dir), meta, progress=bar)
        bar.close()
        t["write"] = time.perf_counter() - t0
        res = AnnotateResult(out, mode, pres, world_from_obj, extra, t, n)
        if settings.report:
            from partpose.annotate.report import write_report

            t0 = time.perf_counter()
            write_report(tmp / "report", res, seq, images, catalog, fused, visib, settings.overlays)
            t["report"] = time.perf_counter() - t0
    return res


def _check_depth_units(seq, dets, cw) -> None:
    """Board corners seen in depth must be at the depth the board pose says: a ratio near 1000 or 1/1000 is a
    metre / millimetre mix-up of the depth_scale or of the board file."""
    ratios = []
    for i, p in cw.items():
        d = seq.depth(i)
        det = dets[i]
        z = p.apply(det.xyz)[:, 2]
        u = np.clip(np.round(det.uv[:, 0]).astype(int), 0, d.shape[1] - 1)
        v = np.clip(np.round(det.uv[:, 1]).astype(int), 0, d.shape[0] - 1)
        m = d[v, u]
        ok = m > 0
        ratios += list(m[ok] / z[ok])
        if len(ratios) > 200:
            break
    if not ratios:
        return
    r = float(np.median(ratios))
    if not 0.8 < r < 1.25:
        hint = "depth in metres or depth_scale wrong?" if r < 0.1 else (
            "board sizes in metres?" if r > 10 else "depth_scale or the board's square_mm wrong?")
        raise InputError(f"{seq.camera_path} / {seq.board_path}: the depth at the board corners is {r:.4g} x the "
                         f"depth from the board pose ({hint}); depth x depth_scale and the board must both be mm")


def _depth_path(seq, images, kept, cw, catalog, obj_ids, settings, pairs, t, quiet):
    from partpose.annotate.fusion import fuse

    t0 = time.perf_counter()
    bar = _Bar(len(kept), "TSDF fusion", quiet)
    fused = fuse(((images[i], seq.depth(i), cw[i]) for i in kept), seq.camera, seq.board.size_mm,
                 settings.fusion, progress=bar)
    bar.close()
    t["fusion"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bar = _Bar(len(obj_ids), "register CAD", quiet)
    al = align_depth(fused.points, fused.normals, catalog, obj_ids, seq.board.size_mm, settings.align, pairs,
                     progress=bar)
    bar.close()
    t["registration"] = time.perf_counter() - t0
    extra = {str(a.obj_id): {"fitness": a.fitness, "rmse_mm": a.rmse_mm, "source": a.source} for a in al}
    return {a.obj_id: a.world_from_obj for a in al}, extra, fused


def _multiview_path(seq, images, kept, cw, catalog, obj_ids, settings, pairs, t, quiet):
    from partpose.annotate.fusion import Fused
    from partpose.annotate.multiview import foreground, init_from_hull, refine_silhouettes, visual_hull

    mv = settings.multiview
    t0 = time.perf_counter()
    board_img = seq.board.image(10.0)
    bar = _Bar(len(kept), "foreground", quiet)
    labels = []
    for i in kept:
        labels.append(foreground(images[i], seq.board, seq.camera, cw[i], mv, board_img))
        bar()
    bar.close()
    t["foreground"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    hull = visual_hull(labels, [cw[i] for i in kept], seq.camera, seq.board.size_mm, mv)
    t["visual_hull"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # a rough start is enough (the silhouettes refine it): a coarser "fine" ICP
    hull_align = replace(settings.align, board_clearance_mm=0.0, claim_mm=mv.hull_claim_mm, model_points=20000,
                         fine_voxel_mm=2.0)
    init = init_from_hull(hull, catalog, obj_ids, seq.board.size_mm, hull_align, pairs)
    t["hull_registration"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bar = _Bar(mv.rounds, "silhouettes", quiet)
    poses, fig = refine_silhouettes(labels, [cw[i] for i in kept], seq.camera, catalog, init, mv, progress=bar)
    bar.close()
    t["silhouette_alignment"] = time.perf_counter() - t0
    fig["init_world_from_obj"] = {str(o): p.to_list16() for o, p in init.items()}
    pts = np.concatenate(hull.components()) if hull.components() else np.zeros((0, 3))
    return poses, fig, Fused(pts, np.zeros_like(pts), np.full_like(pts, 0.6), None)
