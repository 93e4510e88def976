"""Apply a trained sim->real generator to a BOP dataset (labels untouched) and score image sets.

``apply_dataset`` writes the same dataset with every ``rgb/`` image translated at full resolution and every other
file (labels, masks, depth, models, cameras) hard-linked or copied byte for byte. Translation is a fully
convolutional per-pixel mapping, so geometry should not move; ``geometry_check`` measures that per image: the
global shift between input and output (phase correlation of the gray images, px) and how strongly the output's
edges sit on the visible-mask boundaries relative to the input's."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from partpose.data.io import read_image, write_image_atomic, write_json_atomic
from partpose.errors import InputError
from partpose.realism.patches import IMAGE_EXTS


def translate_image(generator, image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> translated (H, W, 3) uint8, reflect-padded to a multiple of 4 and cropped back."""
    import torch

    h, w = image.shape[:2]
    ph, pw = (-h) % 4, (-w) % 4
    t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float()[None] / 127.5 - 1.0
    if ph or pw:
        t = torch.nn.functional.pad(t, (0, pw, 0, ph), mode="reflect")
    with torch.no_grad():
        out = generator(t)[0, :, :h, :w]
    return ((out.clamp(-1, 1) + 1) * 127.5).round().byte().permute(1, 2, 0).numpy()


def _gray(im):
    import cv2

    return cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float32)


def geometry_check(before: np.ndarray, after: np.ndarray, masks: list[np.ndarray]) -> dict:
    """Shift (px) between two images by phase correlation, and the mean Sobel magnitude on the masks' boundaries
    divided by the image mean, before and after (values near each other: the edges stayed on the masks)."""
    import cv2

    a, b = _gray(before), _gray(after)
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, win)

    def ratio(g):
        mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
        vals = []
        for m in masks:
            m = m.astype(np.uint8)
            edge = (m - cv2.erode(m, np.ones((3, 3), np.uint8))).astype(bool)
            if edge.sum() >= 10:
                vals.append(mag[edge].mean() / max(mag.mean(), 1e-6))
        return float(np.mean(vals)) if vals else float("nan")

    return {"shift_px": float(np.hypot(dx, dy)), "edge_ratio_before": ratio(a), "edge_ratio_after": ratio(b)}


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _walk(root: Path) -> tuple[list[Path], list[Path]]:
    """(regular files, symlinks) under ``root``, sorted. A symlinked scene folder (one with ``rgb/``, e.g. a union
    dataset's ``train_synth/000002 -> other/train_synth/000000``) is entered: its images must be translated; other
    symlinked folders (``models -> ...``) and files are kept as links."""
    files, links = [], []
    for d, dirs, names in os.walk(root):
        for n in dirs + names:
            p = Path(d) / n
            if p.is_symlink() and p.is_dir() and (p / "rgb").is_dir():
                sub_files, sub_links = _walk(p)
                files += sub_files
                links += sub_links
            elif p.is_symlink():
                links.append(p)
            elif n in names:
                files.append(p)
    return sorted(files), sorted(links)


def _is_rgb(rel: Path) -> bool:
    return len(rel.parts) >= 2 and rel.parts[-2] == "rgb" and rel.suffix.lower() in IMAGE_EXTS


def apply_dataset(generator, data: Path, out: Path, scenes: list[int] | None = None, progress: bool = True) -> dict:
    """Write ``out`` = ``data`` with translated rgb images (same names, formats, sizes); ``scenes`` restricts the
    split scenes written (each written scene complete). Returns the report (also ``out/realism_apply.json``)."""
    from tqdm import tqdm

    data, out = Path(data).resolve(), Path(out).resolve()
    if not data.is_dir():
        raise InputError(f"{data}: dataset folder not found")
    if out == data or data in out.parents:
        raise InputError(f"{out}: output must not be inside the input dataset")
    if out.exists() and any(out.iterdir()):
        raise InputError(f"{out}: exists and is not empty")
    files, links = _walk(data)

    def keep(rel: Path) -> bool:  # <split>/<scene>/... filtered by --scenes; everything else kept
        if scenes is None or len(rel.parts) < 3 or not rel.parts[1].isdigit():
            return True
        return int(rel.parts[1]) in scenes

    files = [p for p in files if keep(p.relative_to(data))]
    rgb = [p for p in files if _is_rgb(p.relative_to(data))]
    if not rgb:
        raise InputError(f"{data}: no <split>/<scene>/rgb images to translate")
    for p in links:  # e.g. models -> a shared models folder: the same link (to its resolved target)
        if keep(p.relative_to(data)):
            dst = out / p.relative_to(data)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.symlink_to(p.resolve(), target_is_directory=p.is_dir())
    for p in files:
        if not _is_rgb(p.relative_to(data)):
            _link_or_copy(p, out / p.relative_to(data))
    checks = []
    for p in tqdm(rgb, desc="translate", unit="img", disable=not progress):
        im = read_image(p)
        tr = translate_image(generator, im)
        dst = out / p.relative_to(data)
        dst.parent.mkdir(parents=True, exist_ok=True)
        write_image_atomic(dst, tr)
        masks = [read_image(m, "gray") > 127 for m in sorted((p.parent.parent / "mask_visib").glob(f"{p.stem}_*.png"))]
        checks.append(geometry_check(im, tr, masks))
    shift = np.array([c["shift_px"] for c in checks])
    eb = np.array([c["edge_ratio_before"] for c in checks])
    ea = np.array([c["edge_ratio_after"] for c in checks])
    report = {"source": str(data), "images_translated": len(rgb), "files_linked_or_copied": len(files) - len(rgb),
              "symlinks_kept": [str(p.relative_to(data)) for p in links],
              "shift_px_median": float(np.median(shift)), "shift_px_max": float(shift.max()),
              "edge_ratio_before_mean": float(np.nanmean(eb)) if np.isfinite(eb).any() else None,
              "edge_ratio_after_mean": float(np.nanmean(ea)) if np.isfinite(ea).any() else None}
    write_json_atomic(out / "realism_apply.json", report)
    return report
