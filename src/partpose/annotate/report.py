"""The annotation report (``report/`` in the dataset): ``report.md`` with per-frame reprojection errors, dropped
frames and their reasons, the parts' fits and the step times; ``reprojection.png``; ``scene.png`` (the fused
cloud, or the visual hull, with the registered CAD points, seen from above and from the side); ``overlays.png``
(the projected models on sample frames: a person checks the labels here); ``scene.ply`` (the fused cloud in the
board frame, mm: pick points in it for ``--init-pairs``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLORS = [(255, 64, 64), (64, 220, 64), (64, 128, 255), (255, 200, 0), (255, 0, 255), (0, 230, 230)]


def _reprojection_png(path: Path, frames) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6, 0.25 * len(frames)), 3))
    x = np.arange(len(frames))
    ba = [f.rms_px if not f.dropped else np.nan for f in frames]
    pnp = [f.rms_pnp_px for f in frames]
    ax.bar(x - 0.2, pnp, 0.4, label="PnP", color="#999999")
    ax.bar(x + 0.2, ba, 0.4, label="bundle adjusted", color="#3070c0")
    for i, f in enumerate(frames):
        if f.dropped:
            ax.axvspan(i - 0.5, i + 0.5, color="#ff8080", alpha=0.4)
    ax.set_xlabel("frame")
    ax.set_ylabel("RMS reprojection (px)")
    ax.set_title("board corner reprojection per frame (red: dropped)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _scene_png(path: Path, points, world_from_obj, catalog) -> None:
    """Top and side views of the scene; points above the board coloured by their distance to the nearest
    registered CAD surface point (a right registration leaves no part point far from its model)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    p = points[rng.choice(len(points), min(len(points), 60000), replace=False)] if len(points) else points
    cad = np.concatenate([P.apply(catalog[o].sample_points(20000, seed=0)) for o, P in world_from_obj.items()])
    d, _ = cKDTree(cad).query(p)
    above = p[:, 2] < -2.0
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    sc = None
    for ax, (a, b, name) in zip(axes, ((0, 1, "top (x, y)"), (0, 2, "side (x, z; z into the board)"))):
        ax.scatter(p[~above, a], p[~above, b], s=0.2, c="#bbbbbb")
        sc = ax.scatter(p[above, a], p[above, b], s=0.5, c=d[above], cmap="turbo", vmin=0.0, vmax=5.0)
        for o, P in world_from_obj.items():
            c = P.apply(catalog[o].vertices.mean(axis=0)[None])[0]
            ax.annotate(f"obj {o}", (c[a], c[b]), color="black", fontsize=9, ha="center")
        ax.set_aspect("equal")
        ax.set_title(name)
    fig.colorbar(sc, ax=axes, label="distance to the registered CAD (mm)", shrink=0.8)
    fig.suptitle("fused scene (board frame, mm): grey = board, colour = distance of the part points to the CAD")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def overlay(rgb, renderer, obj_ids, poses, camera) -> np.ndarray:
    """``rgb`` with each part's rendered outline (visible part thick, hidden part thin) and a light tint."""
    import cv2

    out = renderer.render(list(zip(obj_ids, poses)), camera, rgb=False, depth=False, masks=True)
    img = rgb.copy()
    for k in range(len(obj_ids)):
        c = COLORS[k % len(COLORS)]
        vis = out.masks_visib[k].astype(np.uint8)
        img[vis > 0] = (0.75 * img[vis > 0] + 0.25 * np.array(c)).astype(np.uint8)
        cnt, _ = cv2.findContours(out.masks_amodal[k].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, cnt, -1, c, 1)
        cnt, _ = cv2.findContours(vis, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, cnt, -1, c, 2 if camera.width >= 480 else 1)
    return img


def write_report(folder: Path, res, seq, images, catalog, fused, visib, n_overlays: int = 4) -> Path:
    from partpose.data.io import write_image_atomic, write_text_atomic
    from partpose.render.renderer import Renderer

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frames = res.poses.frames
    _reprojection_png(folder / "reprojection.png", frames)
    if fused is not None and len(fused.points):
        _scene_png(folder / "scene.png", fused.points, res.world_from_obj, catalog)
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fused.points))
        pcd.colors = o3d.utility.Vector3dVector(fused.colors)
        o3d.io.write_point_cloud(str(folder / "scene.ply"), pcd)
    cw = res.cam_from_world
    kept = sorted(cw)
    obj_ids = list(res.world_from_obj)
    picks = [kept[int(round(j))] for j in np.linspace(0, len(kept) - 1, min(n_overlays, len(kept)))]
    tiles = []
    with Renderer(seq.camera.width, seq.camera.height) as r:
        for o in obj_ids:
            r.add_model(catalog[o], o)
        for i in picks:
            tiles.append(overlay(images[i], r, obj_ids, [cw[i] @ res.world_from_obj[o] for o in obj_ids],
                                 seq.camera))
    if tiles:
        cols = 2 if len(tiles) > 1 else 1
        rows = (len(tiles) + cols - 1) // cols
        h, w = tiles[0].shape[:2]
        grid = np.zeros((rows * h, cols * w, 3), np.uint8)
        for k, tile in enumerate(tiles):
            grid[(k // cols) * h:(k // cols + 1) * h, (k % cols) * w:(k % cols + 1) * w] = tile
        write_image_atomic(folder / "overlays.png", grid)
    kept_rms = [f.rms_px for f in frames if not f.dropped]
    L = [f"# Annotation report ({res.mode})", "",
         f"Sequence `{seq.root}`: {len(frames)} frames, {len(kept)} kept, {len(frames) - len(kept)} dropped. "
         f"Board {seq.board.squares_x}x{seq.board.squares_y} squares of {seq.board.square_mm:g} mm. "
         f"Bundle adjustment: RMS reprojection {res.poses.ba_cost.get('initial_rms_px', float('nan')):.3f} px "
         f"(PnP) -> {res.poses.ba_cost.get('final_rms_px', float('nan')):.3f} px; median per frame "
         f"{np.median(kept_rms):.3f} px, max {np.max(kept_rms):.3f} px.", "",
         "![reprojection](reprojection.png)", "", "## Parts (world = board frame, mm)", "",
         "| obj_id | fit | detail | world_from_obj t (mm) |", "|---|---|---|---|"]
    for o, P in res.world_from_obj.items():
        a = res.alignment.get(str(o), {}) if isinstance(res.alignment, dict) else {}
        fit = f"{a['fitness']:.3f}" if "fitness" in a else "-"
        detail = f"{a.get('source', '')} rmse {a['rmse_mm']:.3f} mm" if "rmse_mm" in a else res.mode
        L.append(f"| {o} | {fit} | {detail} | {' '.join(f'{x:.2f}' for x in P.t)} |")
    if "silhouette_rms_px" in res.alignment:
        L += ["", "Silhouette alignment RMS per round (px): " +
              ", ".join(f"{x:.2f}" for x in res.alignment["silhouette_rms_px"])]
    L += ["", "Check the labels: every outline must sit on its part (thick: visible, thin: hidden part).", "",
          "![overlays](overlays.png)", ""]
    if (folder / "scene.png").exists():
        L += ["![scene](scene.png)", "", "`scene.ply`: the fused scene (board frame, mm) for picking "
              "`--init-pairs` points.", ""]
    L += ["## Frames", "", "| frame | im_id | corners | PnP px | BA px | visib_fract per part | dropped |",
          "|---|---|---|---|---|---|---|"]
    for i, f in enumerate(frames):
        vf = " ".join(f"{v:.2f}" for v in visib.get(i, [])) if visib else ""
        ba = f"{f.rms_px:.3f}" if not f.dropped and np.isfinite(f.rms_px) else "-"
        pnp = f"{f.rms_pnp_px:.3f}" if np.isfinite(f.rms_pnp_px) else "-"
        L.append(f"| {f.name} | {i} | {f.n_corners} | {pnp} | {ba} | {vf} | {f.dropped} |")
    L += ["", "## Time per step", "", "| step | s | s / frame |", "|---|---|---|"]
    for k, v in res.timings.items():
        L.append(f"| {k} | {v:.2f} | {v / max(len(frames), 1):.3f} |")
    write_text_atomic(folder / "report.md", "\n".join(L) + "\n")
    return folder / "report.md"
