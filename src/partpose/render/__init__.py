"""Offscreen moderngl/EGL renderer: RGB, z-depth (mm), instance ids, visible and amodal masks.

See ``docs/ARCHITECTURE.md`` ("Renderer API") and :mod:`partpose.render.renderer` for conventions.
"""

from partpose.render.lighting import MAX_LIGHTS, Light, Lighting
from partpose.render.renderer import Renderer, RenderOutput, projection_from_K

__all__ = ["MAX_LIGHTS", "Light", "Lighting", "RenderOutput", "Renderer", "projection_from_K"]
