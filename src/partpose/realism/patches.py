"""Training images and random patches for unpaired translation.

Synthetic images come from a BOP dataset (every ``<split>/<scene>/rgb/*`` image; ``scene_gt_info.json`` boxes,
when present, centre half the crops on a pasted part, where the seams are). Real images are any folder of images
of the target camera (unlabelled: for LM-O only the 40 dev images of scene 2, and never their labels)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partpose.data.io import read_image, read_json
from partpose.errors import InputError

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".bmp")


def synthetic_image_paths(dataset: Path) -> list[Path]:
    """Every ``*/<scene>/rgb/<image>`` under a BOP dataset root (or under one split folder), sorted."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise InputError(f"{dataset}: dataset folder not found")
    paths = sorted(p for pat in ("*/*/rgb/*", "*/rgb/*") for p in dataset.glob(pat) if p.suffix.lower() in IMAGE_EXTS)
    if not paths:
        raise InputError(f"{dataset}: no BOP images (<split>/<scene>/rgb/*) found")
    return paths


def real_image_paths(folder: Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: folder of real images not found")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if len(paths) < 2:
        raise InputError(f"{folder}: needs at least 2 images, found {len(paths)}")
    return paths


def boxes_for(path: Path) -> list[tuple[int, int, int, int]]:
    """Visible boxes (x, y, w, h) px of a BOP image from its scene's ``scene_gt_info.json`` ([] when absent)."""
    info = path.parent.parent / "scene_gt_info.json"
    if not info.exists():
        return []
    entries = read_json(info).get(str(int(path.stem)), [])
    return [tuple(int(v) for v in e["bbox_visib"]) for e in entries if e.get("bbox_visib", [0, 0, 0, 0])[2] > 0]


@dataclass
class PatchSampler:
    """Random (B, 3, P, P) float32 patches in [-1, 1] from images held in memory (uint8 RGB), horizontal flips."""

    images: list[np.ndarray]
    boxes: list[list[tuple[int, int, int, int]]]
    patch_px: int
    seed: int = 0
    box_fraction: float = 0.5

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        small = [im.shape for im in self.images if min(im.shape[:2]) < self.patch_px]
        if small:
            raise InputError(f"images smaller than the {self.patch_px} px patch: {small[0]}")

    def crop(self) -> np.ndarray:
        i = int(self.rng.integers(len(self.images)))
        im, p = self.images[i], self.patch_px
        h, w = im.shape[:2]
        if self.boxes[i] and self.rng.random() < self.box_fraction:
            x, y, bw, bh = self.boxes[i][int(self.rng.integers(len(self.boxes[i])))]
            cx = x + bw * self.rng.random()
            cy = y + bh * self.rng.random()
            x0, y0 = int(np.clip(cx - p / 2, 0, w - p)), int(np.clip(cy - p / 2, 0, h - p))
        else:
            x0, y0 = int(self.rng.integers(w - p + 1)), int(self.rng.integers(h - p + 1))
        c = im[y0:y0 + p, x0:x0 + p]
        return c[:, ::-1] if self.rng.random() < 0.5 else c

    def batch(self, n: int) -> np.ndarray:
        b = np.stack([self.crop() for _ in range(n)]).astype(np.float32)
        return np.ascontiguousarray(b.transpose(0, 3, 1, 2)) / 127.5 - 1.0


def subset(paths: list[Path], limit: int, seed: int) -> list[Path]:
    """A reproducible random subset of at most ``limit`` paths (all when ``limit`` <= 0), in sorted order."""
    if 0 < limit < len(paths):
        idx = np.sort(np.random.default_rng(seed).choice(len(paths), limit, replace=False))
        paths = [paths[i] for i in idx]
    return paths


def read_all(paths: list[Path]) -> list[np.ndarray]:
    return [read_image(p) for p in paths]
