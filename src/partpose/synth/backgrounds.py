"""Procedural backgrounds and floor textures (fast, numpy + OpenCV, deterministic for a generator).

Kinds: fractal value noise in random colours, gradients, stripes/checkers, "clutter" (many random shapes at
several scales, blurred: looks more like a photo of a workshop than noise does), wood/metal-like anisotropic
noise. Optional photos from a folder (``PhotoBackgrounds``) for cut-and-paste or LM-style backgrounds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

KINDS = ("noise", "gradient", "stripes", "clutter", "brushed")


def _resize(a: np.ndarray, w: int, h: int, interp=None) -> np.ndarray:
    import cv2

    return cv2.resize(a, (w, h), interpolation=cv2.INTER_CUBIC if interp is None else interp)


def _random_colors(rng, n: int) -> np.ndarray:
    """n RGB colours in [0, 1], mostly muted (industrial scenes) with some saturated ones."""
    import cv2

    hsv = np.stack([rng.uniform(0, 180, n), rng.uniform(0, 255, n) * rng.uniform(0.2, 1.0),
                    rng.uniform(40, 255, n)], axis=1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0].astype(np.float32) / 255.0


def fractal_noise(rng, w: int, h: int, octaves: int = 4, base: int = 4) -> np.ndarray:
    """(h, w) float32 in [0, 1]: value noise summed over octaves (upsampled random grids)."""
    out = np.zeros((h, w), np.float32)
    amp, tot = 1.0, 0.0
    cells = base
    for _ in range(octaves):
        gw, gh = max(2, int(cells * w / max(w, h)) + 1), max(2, int(cells * h / max(w, h)) + 1)
        out += amp * _resize(rng.random((gh, gw), dtype=np.float32), w, h)
        tot += amp
        amp *= 0.5
        cells *= 2
    out /= tot
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _colorize(t: np.ndarray, rng) -> np.ndarray:
    """Map t in [0, 1] through a random 3-colour ramp (a 256-entry lookup table)."""
    import cv2

    c = _random_colors(rng, 3)
    s = np.linspace(0.0, 1.0, 256, dtype=np.float32)[:, None]
    lut = np.where(s < 0.5, c[0] * (1 - 2 * s) + c[1] * 2 * s, c[1] * (2 - 2 * s) + c[2] * (2 * s - 1))
    lut8 = np.clip(lut * 255.0, 0, 255).astype(np.uint8).reshape(256, 1, 3)
    idx = np.clip(t * 255.0, 0, 255).astype(np.uint8)
    return cv2.LUT(cv2.merge([idx, idx, idx]), lut8).astype(np.float32) * np.float32(1.0 / 255.0)


def background(rng: np.random.Generator, w: int, h: int, kind: str | None = None) -> np.ndarray:
    """A random (h, w, 3) uint8 RGB background of ``kind`` (random kind when None)."""
    import cv2

    kind = kind or KINDS[int(rng.integers(len(KINDS)))]
    if kind == "noise":
        img = _colorize(fractal_noise(rng, w, h, octaves=int(rng.integers(2, 6)), base=int(rng.integers(2, 8))), rng)
    elif kind == "gradient":
        c = _random_colors(rng, 2)
        ang = rng.uniform(0, 2 * np.pi)
        x, y = np.meshgrid(np.linspace(-1, 1, w, dtype=np.float32), np.linspace(-1, 1, h, dtype=np.float32))
        t = np.clip(0.5 + 0.5 * (np.cos(ang) * x + np.sin(ang) * y), 0, 1)[..., None]
        img = c[0] * (1 - t) + c[1] * t
        img = img + 0.15 * (fractal_noise(rng, w, h, 3, 8)[..., None] - 0.5)
    elif kind == "stripes":
        c = _random_colors(rng, 2)
        period = rng.uniform(8, 80)
        ang = rng.uniform(0, np.pi)
        x, y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        s = np.cos(ang) * x + np.sin(ang) * y
        t = (np.floor(s / period) % 2).astype(np.float32)
        if rng.random() < 0.5:  # checker
            s2 = -np.sin(ang) * x + np.cos(ang) * y
            t = np.abs(t - (np.floor(s2 / period) % 2).astype(np.float32))
        img = c[0] * (1 - t[..., None]) + c[1] * t[..., None]
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 2.0))
    elif kind == "clutter":
        base = _colorize(fractal_noise(rng, w // 4, h // 4, 3, 3), rng)
        img = _resize(base, w, h)
        canvas = (img * 255).astype(np.uint8)
        n = int(rng.integers(20, 70))
        cols = (_random_colors(rng, n) * 255).astype(np.uint8)
        for i in range(n):
            size = float(rng.uniform(0.02, 0.3)) * max(w, h) * (0.4 if i > n // 2 else 1.0)
            cx, cy = rng.uniform(-0.1, 1.1) * w, rng.uniform(-0.1, 1.1) * h
            col = tuple(int(v) for v in cols[i])
            s = rng.random()
            if s < 0.35:
                cv2.circle(canvas, (int(cx), int(cy)), max(1, int(size / 2)), col, -1, cv2.LINE_AA)
            elif s < 0.7:
                k = int(rng.integers(3, 7))
                ang = np.sort(rng.uniform(0, 2 * np.pi, k))
                rad = size * rng.uniform(0.3, 0.7, k)
                pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
                cv2.fillPoly(canvas, [pts], col, cv2.LINE_AA)
            else:
                p2 = (int(cx + rng.normal() * size), int(cy + rng.normal() * size))
                cv2.line(canvas, (int(cx), int(cy)), p2, col, max(1, int(size * rng.uniform(0.02, 0.15))), cv2.LINE_AA)
        canvas = cv2.GaussianBlur(canvas, (0, 0), rng.uniform(0.5, 3.0))
        img = canvas.astype(np.float32) / 255.0
        img = img * (0.75 + 0.5 * fractal_noise(rng, w, h, 2, 2)[..., None])  # uneven illumination
    elif kind == "brushed":  # anisotropic streaks: brushed metal / wood / conveyor belt
        sw = max(2, int(rng.uniform(2, 12)))
        n = rng.random((sw, w), dtype=np.float32) if rng.random() < 0.5 else rng.random((h, sw), dtype=np.float32)
        t = _resize(n, w, h, cv2.INTER_LINEAR)
        t = 0.6 * t + 0.4 * fractal_noise(rng, w, h, 3, 4)
        img = _colorize(t * 0.6 + 0.2, rng)
    else:
        raise ValueError(f"unknown background kind {kind!r}")
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


class PhotoBackgrounds:
    """Random crops of photos from a folder (JPEG/PNG), resized to the output size; falls back to procedural."""

    def __init__(self, folder, max_files: int = 5000):
        self.files = []
        if folder:
            d = Path(folder)
            self.files = sorted(p for p in d.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[:max_files]

    def __len__(self) -> int:
        return len(self.files)

    def sample(self, rng, w: int, h: int) -> np.ndarray:
        import cv2

        from partpose.data.io import read_image

        if not self.files:
            return background(rng, w, h)
        im = read_image(self.files[int(rng.integers(len(self.files)))], "color")
        ih, iw = im.shape[:2]
        s = max(w / iw, h / ih) * rng.uniform(1.0, 1.6)
        im = cv2.resize(im, (max(w, round(iw * s)), max(h, round(ih * s))), interpolation=cv2.INTER_AREA)
        y0 = int(rng.integers(0, im.shape[0] - h + 1))
        x0 = int(rng.integers(0, im.shape[1] - w + 1))
        out = im[y0:y0 + h, x0:x0 + w]
        if rng.random() < 0.5:
            out = out[:, ::-1]
        return np.ascontiguousarray(out)
