"""Looking at a synthetic split: occlusion histogram (1 - visib_fract) and a contact sheet with GT boxes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from partpose.data.io import read_image, read_json


def _scene_dirs(root, split: str) -> list[Path]:
    d = Path(root) / split
    return sorted(p for p in d.iterdir() if p.is_dir() and p.name.isdigit()) if d.is_dir() else []


def occlusion_values(root, split: str = "train_synth") -> np.ndarray:
    """Occlusion (1 - visib_fract) of every annotated instance."""
    vals = []
    for sd in _scene_dirs(root, split):
        p = sd / "scene_gt_info.json"
        if p.exists():
            vals += [1.0 - float(e["visib_fract"]) for v in read_json(p).values() for e in v]
    return np.asarray(vals, dtype=np.float64)


def occlusion_histogram(root, split: str = "train_synth", bins: int = 10) -> str:
    """Text histogram of the instances' occlusion in ``bins`` bins over [0, 1]."""
    occ = occlusion_values(root, split)
    if occ.size == 0:
        return "no instances"
    counts, edges = np.histogram(occ, bins=bins, range=(0.0, 1.0))
    top = max(counts.max(), 1)
    lines = [f"occlusion of {occ.size} instances (1 - visib_fract): mean {occ.mean():.2f}, "
             f">60 %: {np.mean(occ > 0.6) * 100:.1f} %"]
    for c, a, b in zip(counts, edges[:-1], edges[1:]):
        lines.append(f"  {a * 100:3.0f}-{b * 100:3.0f} % {c:6d} {'#' * int(round(40 * c / top))}")
    return "\n".join(lines)


def contact_sheet(root, split: str = "train_synth", n: int = 24, cols: int = 6, width: int = 320,
                  out: Path | None = None) -> Path | None:
    """``ROOT/contact_sheet.png``: the first ``n`` images with each instance's bbox_obj (thin) and bbox_visib
    (thick, with obj_id and visible fraction)."""
    import cv2

    from partpose.synth.writer import write_image_fast

    tiles = []
    for sd in _scene_dirs(root, split):
        gt_p, info_p = sd / "scene_gt.json", sd / "scene_gt_info.json"
        if not gt_p.exists() or not info_p.exists():
            continue
        gt, info = read_json(gt_p), read_json(info_p)
        for k in sorted(gt, key=int):
            rgb_p = next((p for p in (sd / "rgb" / f"{int(k):06d}{e}" for e in (".jpg", ".png")) if p.exists()), None)
            if rgb_p is None:
                continue
            im = read_image(rgb_p, "color").copy()
            for g, inf in zip(gt[k], info[k]):
                hue = (int(g["obj_id"]) * 47) % 180
                col = cv2.cvtColor(np.uint8([[[hue, 255, 255]]]), cv2.COLOR_HSV2RGB)[0, 0].tolist()
                x, y, w, h = inf["bbox_obj"]
                if w > 0:
                    cv2.rectangle(im, (x, y), (x + w - 1, y + h - 1), col, 1)
                x, y, w, h = inf["bbox_visib"]
                if w > 0:
                    cv2.rectangle(im, (x, y), (x + w - 1, y + h - 1), col, 2)
                    cv2.putText(im, f"{g['obj_id']}:{inf['visib_fract']:.2f}", (x + 2, y + 14),
                                cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)
            s = width / im.shape[1]
            tiles.append(cv2.resize(im, (width, round(im.shape[0] * s)), interpolation=cv2.INTER_AREA))
            if len(tiles) >= n:
                break
        if len(tiles) >= n:
            break
    if not tiles:
        return None
    h = tiles[0].shape[0]
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.zeros((rows * h, cols * width, 3), np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * h:(r + 1) * h, c * width:(c + 1) * width] = t[:h]
    out = Path(out) if out else Path(root) / "contact_sheet.png"
    write_image_fast(out, sheet)
    return out
