"""Domain randomisation: lighting and materials, per-instance colour jitter, camera sensor effects (RGB and depth).

Everything is drawn from the generator passed in, so an image's look is a function of its seed only. Labels are
never changed by these effects: they act on pixel values (RGB) or add noise/dropouts to a *copy* of the depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.render.lighting import Light, Lighting


@dataclass(frozen=True)
class RandomizationConfig:
    """Ranges of the randomised quantities (see ``docs/synth.md``)."""

    n_lights: tuple[int, int] = (1, 4)
    ambient: tuple[float, float] = (0.08, 0.5)
    light_distance_mm: tuple[float, float] = (400.0, 3000.0)
    light_intensity: tuple[float, float] = (0.35, 1.0)
    light_tint: float = 0.25  # max deviation of each light colour channel from white
    specular: tuple[float, float] = (0.0, 0.8)  # metal parts: high specular, high shininess
    shininess: tuple[float, float] = (4.0, 128.0)
    metal_prob: float = 0.3  # chance that all parts of an image get a metal-like (grey, specular) look
    color_jitter: float = 0.15
    exposure: tuple[float, float] = (0.7, 1.35)
    gamma: tuple[float, float] = (0.8, 1.25)
    noise_sigma: tuple[float, float] = (0.0, 6.0)  # 8-bit levels
    blur_prob: float = 0.35
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    motion_blur_prob: float = 0.1


def sample_lighting(rng: np.random.Generator, n_instances: int, cfg: RandomizationConfig = RandomizationConfig(),
                    n_parts: int | None = None) -> Lighting:
    """Random lights (count, colour, position in the camera frame), a material (diffuse/specular/shininess),
    metal-like grey overrides for some images and a per-instance colour jitter.

    ``n_parts``: the first ``n_parts`` instances are parts (metal look applies to them); the rest (distractors,
    bin, floor) keep their own colours."""
    lights = []
    for _ in range(int(rng.integers(cfg.n_lights[0], cfg.n_lights[1] + 1))):
        d = rng.normal(size=3)
        d[2] = -abs(d[2]) - 0.2  # on the camera's side of the scene
        d = d / np.linalg.norm(d) * rng.uniform(*cfg.light_distance_mm)
        tint = 1.0 - rng.uniform(0.0, cfg.light_tint, size=3)
        kind = "point" if rng.random() < 0.8 else "directional"
        lights.append(Light(kind, position=tuple(d), direction=tuple(-d / np.linalg.norm(d)),
                            color=tuple(tint), intensity=float(rng.uniform(*cfg.light_intensity))))
    metal = rng.random() < cfg.metal_prob
    spec = float(rng.uniform(*cfg.specular))
    shin = float(np.exp(rng.uniform(np.log(cfg.shininess[0]), np.log(cfg.shininess[1]))))
    overrides = None
    if metal:
        n_parts = n_instances if n_parts is None else n_parts
        grey = rng.uniform(0.35, 0.8, size=(n_parts, 1)) * rng.uniform(0.93, 1.07, size=(n_parts, 3))
        overrides = [tuple(np.clip(g, 0, 1)) for g in grey] + [None] * (n_instances - n_parts)
        spec, shin = float(rng.uniform(0.5, 1.0)), float(rng.uniform(32.0, 128.0))
    return Lighting(ambient=float(rng.uniform(*cfg.ambient)), lights=lights, specular=spec, shininess=shin,
                    instance_colors=overrides, color_jitter=cfg.color_jitter, seed=int(rng.integers(2**31)))


class NoiseBank:
    """A fixed field of unit Gaussian noise; each image uses a random window of it (much faster than drawing
    640x480x3 normals per image, and still deterministic)."""

    def __init__(self, width: int, height: int, pad: int = 64, seed: int = 12345):
        g = np.random.default_rng(seed)
        self.pad = pad
        self.field = g.standard_normal((height + pad, width + pad, 3), dtype=np.float32)

    def window(self, rng, h: int, w: int, channels: int = 3) -> np.ndarray:
        y = int(rng.integers(0, self.field.shape[0] - h + 1))
        x = int(rng.integers(0, self.field.shape[1] - w + 1))
        return self.field[y:y + h, x:x + w, :channels]


def sensor_rgb(rgb: np.ndarray, rng: np.random.Generator, noise: NoiseBank | None = None,
               cfg: RandomizationConfig = RandomizationConfig()) -> np.ndarray:
    """Exposure, gamma, blur (Gaussian or motion), white balance shift and sensor noise on a uint8 RGB image."""
    import cv2

    h, w = rgb.shape[:2]
    gain = rng.uniform(*cfg.exposure) * rng.uniform(0.93, 1.07, size=3)  # exposure x white balance
    gamma = rng.uniform(*cfg.gamma)
    lut = np.clip(((np.arange(256) / 255.0) ** gamma) * 255.0, 0, 255)
    img = np.empty_like(rgb)
    for c in range(3):
        img[..., c] = cv2.LUT(rgb[..., c], np.clip(lut * gain[c], 0, 255).astype(np.uint8))
    r = rng.random()
    if r < cfg.motion_blur_prob:
        k = int(rng.integers(3, 8))
        kern = np.zeros((k, k), np.float32)
        kern[k // 2, :] = 1.0 / k
        M = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), rng.uniform(0, 180), 1.0)
        kern = cv2.warpAffine(kern, M, (k, k))
        img = cv2.filter2D(img, -1, kern / max(kern.sum(), 1e-6))
    elif r < cfg.motion_blur_prob + cfg.blur_prob:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(*cfg.blur_sigma))
    sigma = rng.uniform(*cfg.noise_sigma)
    if sigma > 0.3:
        n = noise.window(rng, h, w) if noise is not None and noise.field.shape[0] >= h else \
            rng.standard_normal((h, w, 3), dtype=np.float32)
        img = cv2.add(img.astype(np.float32), n * np.float32(sigma))
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img


def sensor_depth(depth: np.ndarray, rng: np.random.Generator, noise: NoiseBank | None = None,
                 dropout: float = 1.0) -> np.ndarray:
    """Consumer RGB-D depth (Kinect/RealSense-like) from a clean depth (mm): axial noise growing with z^2
    (Nguyen et al. 2012: 1.2 mm + 1.9 mm (z/m - 0.4)^2), disparity quantisation, dropouts at depth edges and in
    random blobs, and no data beyond the range. 0 = no measurement."""
    import cv2

    h, w = depth.shape
    d = depth.astype(np.float32).copy()
    valid = d > 0
    zm = d * 1e-3
    sigma = 1.2 + 1.9 * (zm - 0.4) ** 2
    n = noise.window(rng, h, w, 1)[..., 0] if noise is not None and noise.field.shape[0] >= h else \
        rng.standard_normal((h, w), dtype=np.float32)
    d = d + n * sigma.astype(np.float32)
    # disparity quantisation (1/8 px for a 575 px x 75 mm baseline sensor)
    fb = 575.0 * 75.0
    disp = np.where(valid, fb / np.maximum(d, 1.0), 0)
    disp = np.round(disp * 8.0) / 8.0
    d = np.where(valid & (disp > 0), fb / np.maximum(disp, 1e-6), 0).astype(np.float32)
    if dropout > 0:
        # edges: strong depth discontinuities lose their pixels (shadowing of the projector)
        gx = cv2.Sobel(depth, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(depth, cv2.CV_32F, 0, 1, ksize=3)
        edge = (np.abs(gx) + np.abs(gy)) > 40.0
        edge = cv2.dilate(edge.view(np.uint8), np.ones((3, 3), np.uint8), iterations=int(rng.integers(1, 3))) > 0
        u = rng.random((h // 4 + 1, w // 4 + 1), dtype=np.float32)
        u = cv2.resize(u, (w, h), interpolation=cv2.INTER_NEAREST)
        drop = edge & (u < 0.6 * dropout)
        # random blobs (specular / dark surfaces)
        blobs = cv2.resize(rng.random((h // 16 + 1, w // 16 + 1), dtype=np.float32), (w, h),
                           interpolation=cv2.INTER_CUBIC)
        drop |= blobs > (1.0 - 0.04 * dropout)
        d[drop] = 0
    d[(depth <= 0) | (d > 4000.0) | (d < 200.0)] = 0
    return d
