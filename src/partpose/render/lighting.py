"""Lighting for the RGB pass: ambient + point/directional lights (Blinn-Phong), per-instance colour control.

All positions and directions are in the camera frame (OpenCV: x right, y down, z forward), mm.
Colours are linear RGB multipliers in [0, 1] (a light's ``intensity`` scales its colour).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from partpose.errors import InputError

#: Most lights one render can use (uniform array size in the shader).
MAX_LIGHTS = 8


def _vec3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be 3 finite numbers, got {x!r}")
    return a


@dataclass
class Light:
    """One light. ``kind="point"``: at ``position`` (camera frame, mm). ``kind="directional"``: parallel rays
    travelling along ``direction`` (camera frame; ``(0, 0, 1)`` shines from the camera into the scene)."""

    kind: str = "point"
    position: tuple = (0.0, 0.0, 0.0)
    direction: tuple = (0.0, 0.0, 1.0)
    color: tuple = (1.0, 1.0, 1.0)
    intensity: float = 1.0

    def as_uniform(self) -> tuple[np.ndarray, np.ndarray]:
        """``(vec4, vec3)``: xyz = position (w=1) or direction *towards* the light (w=0); colour * intensity."""
        col = _vec3(self.color, "light color") * float(self.intensity)
        if not np.isfinite(col).all() or (col < 0).any():
            raise InputError(f"light color/intensity must be finite and >= 0, got {self.color!r} x {self.intensity!r}")
        if self.kind == "point":
            return np.append(_vec3(self.position, "light position"), 1.0), col
        if self.kind == "directional":
            d = _vec3(self.direction, "light direction")
            n = np.linalg.norm(d)
            if n == 0:
                raise InputError("directional light needs a non-zero direction")
            return np.append(-d / n, 0.0), col
        raise InputError(f"light kind must be 'point' or 'directional', got {self.kind!r}")


@dataclass
class Lighting:
    """Shading parameters for :meth:`Renderer.render`.

    ``ambient``: scalar or RGB ambient term. ``lights``: up to 8 :class:`Light`. ``specular`` (strength) and
    ``shininess`` (Blinn-Phong exponent). ``instance_colors``: optional per-instance RGB in [0, 1] (index ``i`` of
    the render list; ``None`` entries keep the model's own colours) replacing vertex colours/texture.
    ``color_jitter``: each instance's base colour is multiplied per channel by ``U(1-j, 1+j)`` drawn from
    ``seed`` (``None`` = fresh randomness each call). ``default_color``: RGB in [0, 1] for meshes without
    vertex colours or texture.
    """

    ambient: float | tuple = 0.3
    lights: list = field(default_factory=lambda: [Light()])
    specular: float = 0.2
    shininess: float = 32.0
    instance_colors: list | None = None
    color_jitter: float = 0.0
    seed: int | None = None
    default_color: tuple = (0.7, 0.7, 0.7)

    def validate(self) -> None:
        _vec3(self.ambient, "ambient")
        if len(self.lights) > MAX_LIGHTS:
            raise InputError(f"at most {MAX_LIGHTS} lights are supported, got {len(self.lights)}")
        for x, name in ((self.specular, "specular"), (self.shininess, "shininess"), (self.color_jitter, "color_jitter")):
            if not np.isfinite(float(x)) or float(x) < 0:
                raise InputError(f"{name} must be finite and >= 0, got {x!r}")
        c = _vec3(self.default_color, "default_color")
        if (c < 0).any() or (c > 1).any():
            raise InputError(f"default_color must be RGB in [0, 1], got {self.default_color!r}")

    def instance_factors(self, n: int) -> list[tuple[np.ndarray | None, np.ndarray]]:
        """Per instance ``(override_rgb or None, multiplicative tint)``."""
        over = list(self.instance_colors or [])
        if len(over) > n:
            raise InputError(f"instance_colors has {len(over)} entries for {n} instances")
        over += [None] * (n - len(over))
        out = []
        rng = np.random.default_rng(self.seed) if self.color_jitter > 0 else None
        for c in over:
            if c is not None:
                c = _vec3(c, "instance color")
                if (c < 0).any() or (c > 1).any():
                    raise InputError(f"instance colors must be RGB in [0, 1], got {c.tolist()}")
            tint = np.ones(3)
            if rng is not None:
                j = float(self.color_jitter)
                tint = rng.uniform(1.0 - j, 1.0 + j, size=3).clip(0.0, None)
            out.append((c, tint))
        return out

    @classmethod
    def random(cls, rng=None, n_lights=(1, 3), ambient=(0.1, 0.5), distance_mm=(300.0, 2000.0), color_jitter=0.1):
        """Domain-randomised lighting: 1-3 point lights around the camera with random warm/cool tints."""
        rng = np.random.default_rng(rng)
        lights = []
        for _ in range(int(rng.integers(n_lights[0], n_lights[1] + 1))):
            d = rng.normal(size=3)
            d[2] = -abs(d[2])  # lights behind/around the camera, facing the scene
            d = d / np.linalg.norm(d) * rng.uniform(*distance_mm)
            col = rng.uniform(0.75, 1.0, size=3)
            lights.append(Light("point", position=tuple(d), color=tuple(col), intensity=float(rng.uniform(0.5, 1.0))))
        return cls(
            ambient=float(rng.uniform(*ambient)),
            lights=lights,
            specular=float(rng.uniform(0.0, 0.6)),
            shininess=float(rng.uniform(4.0, 64.0)),
            color_jitter=color_jitter,
            seed=int(rng.integers(2**31)),
        )
