"""Offscreen OpenGL renderer (moderngl, standalone EGL context; Mesa llvmpipe works) for RGB, depth and masks.

Conventions
-----------
* Ideal pinhole from OpenCV ``K``; pixel (u, v) has its centre at integer coordinates (BOP/OpenCV). A pixel is
  covered when its centre lies inside a projected triangle (GL rasterisation rule), no multisampling.
* Returned arrays are image-ordered: row 0 is the top row (v = 0). No flip is needed: the projection maps image
  row v to GL window row v, so ``glReadPixels`` returns rows top-first.
* ``depth`` is camera-space z in mm written by the fragment shader to a float32 attachment (exact for planes up
  to float32 rounding), 0 where nothing was rendered. The hardware z-buffer is only used for visibility, with
  near/far fitted per call to the instances' bounding spheres.
* ``inst`` holds the index (into the ``render`` list) of the visible instance, -1 for background.
* RGB background is black unless ``background`` (H, W, 3) uint8 is given; it is composited where ``inst == -1``.
  Callers doing their own compositing can use ``inst >= 0`` as a hard alpha mask.

One GL context per ``Renderer`` and per process, created lazily on the first ``render`` and current only while a
call of that renderer touches GL (:mod:`partpose.render.context`: two renderers in one thread each draw into
their own context); models added before that are uploaded then (once). The pieces: the context in
:mod:`~partpose.render.context`, the models' CPU copies and GL upload in :mod:`~partpose.render.meshes`, the
shaders, framebuffers and draws in :mod:`~partpose.render.passes`; this module checks the input and runs them.

A ``Renderer`` pickles without its GL state (meshes are re-uploaded in the receiving process, e.g. ``spawn``
pools), and one that has not rendered yet may be inherited through ``fork``. Forking after the parent rendered
is refused with an InputError: Mesa EGL hangs in a child forked from a process that already holds any EGL
context, so with ``fork`` pools create no context in the parent (or use ``spawn``/``forkserver``).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.render.context import GLContext
from partpose.render.lighting import Lighting
from partpose.render.meshes import Mesh, release_gl, upload
from partpose.render.passes import Passes, projection_from_K

__all__ = ["RenderOutput", "Renderer", "projection_from_K"]


@dataclass
class RenderOutput:
    """Result of :meth:`Renderer.render`; fields not requested are ``None``.

    ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 mm (z), 0 = background; ``inst`` (H, W) int16 visible
    instance index, -1 = background; ``masks_visib[i]`` = ``inst == i``; ``masks_amodal[i]``: instance ``i``
    rendered alone (the full silhouette, occluders ignored).
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    inst: np.ndarray
    masks_visib: list | None
    masks_amodal: list | None


class Renderer:
    """Offscreen renderer. ``Renderer(width, height)`` creates no GL state until the first ``render``.

    The image size follows the camera of each call (framebuffers are re-created when it changes), so
    ``width``/``height`` are only the initial size. Not thread-safe; use one Renderer per process/thread (any
    number of Renderers may share a thread).
    """

    def __init__(self, width: int = 640, height: int = 480, near: float | None = None, far: float | None = None):
        if int(width) <= 0 or int(height) <= 0:
            raise InputError(f"renderer width/height must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.near, self.far = near, far
        self._meshes: dict = {}
        self._gl = GLContext()
        self._passes: Passes | None = None

    # ---- context / resources -------------------------------------------------------------------
    def __getstate__(self):
        d = dict(self.__dict__)
        d["_gl"] = GLContext()
        d["_passes"] = None
        d["_meshes"] = {k: m.without_gl() for k, m in self._meshes.items()}
        return d

    @contextmanager
    def _current(self) -> Iterator:
        """``with self._current() as ctx``: this renderer's ``moderngl.Context`` (programs compiled on first
        use), current in this thread for the block only (see :mod:`partpose.render.context`)."""
        with self._gl.scope() as ctx:
            if self._passes is None:
                self._passes = Passes(ctx)
            yield ctx

    def _context(self):
        """Create the context now (raises InputError where EGL is unavailable); returns it, not current."""
        with self._current() as ctx:
            return ctx

    def gl_info(self) -> dict:
        """moderngl's ``Context.info`` (``GL_RENDERER``, ``GL_VERSION``, limits) of this renderer's context."""
        with self._current() as ctx:
            return dict(ctx.info)

    def release(self) -> None:
        """Free the GL context and all GPU objects (models stay registered and are re-uploaded on next use)."""
        self._gl.release()
        self._passes = None
        for m in self._meshes.values():
            m.gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    # ---- models --------------------------------------------------------------------------------
    def add_model(self, model, key=None) -> None:
        """Register an ``ObjectModel`` (validated now; uploaded to the GPU now if this renderer already has a
        context, else at the first render). ``key`` defaults to ``model.obj_id``; re-adding a key replaces its
        mesh."""
        key = model.obj_id if key is None else key
        mesh = Mesh(model, key)
        old = self._meshes.get(key)
        self._meshes[key] = mesh
        if not self._gl.created:  # no context yet, or inherited through fork: uploaded at the first render
            return
        with self._current() as ctx:  # the old mesh's GL objects and the new ones live in *this* context
            if old is not None:
                release_gl(old)
            upload(ctx, self._passes, mesh)

    def has_model(self, key) -> bool:
        return key in self._meshes

    @property
    def keys(self) -> list:
        return list(self._meshes)

    # ---- input checks --------------------------------------------------------------------------
    def _check(self, instances, camera):
        if not isinstance(camera, Camera):
            raise InputError(f"camera must be a partpose Camera, got {type(camera).__name__}")
        if camera.has_distortion:
            raise InputError("the renderer is an ideal pinhole: undistort the images and pass a camera with dist=0")
        items = []
        for i, item in enumerate(instances):
            try:
                key, pose = item
            except (TypeError, ValueError):
                raise InputError(f"instance {i}: expected (model key, cam_from_obj pose), got {item!r}") from None
            if key not in self._meshes:
                raise InputError(f"instance {i}: unknown model key {key!r}; added models: {list(self._meshes)}")
            if isinstance(pose, Pose):
                T = pose.matrix
            else:
                T = np.asarray(pose, dtype=np.float64)
                if T.shape == (16,):
                    T = T.reshape(4, 4)
                if T.shape == (3, 4):
                    T = np.vstack([T, [0, 0, 0, 1]])
                if T.shape != (4, 4):
                    raise InputError(f"instance {i}: pose must be a Pose or a 4x4 matrix, got shape {T.shape}")
            if not np.all(np.isfinite(T)):
                raise InputError(f"instance {i} ({key!r}): pose contains NaN or inf")
            items.append((self._meshes[key], T))
        return items

    def _near_far(self, items) -> tuple[float, float]:
        if not items:
            return 1.0, 10.0
        zc = np.array([(T[:3, :3] @ m.center + T[:3, 3])[2] for m, T in items])
        r = np.array([m.radius for m, _ in items])
        far = self.far if self.far is not None else float(max((zc + r).max() * 1.01 + 1.0, 2.0))
        near = self.near if self.near is not None else float(max((zc - r).min() * 0.99, 1.0))
        if near >= far:  # everything behind the camera: nothing visible anyway
            near, far = 1.0, 2.0
        return near, far

    # ---- rendering -----------------------------------------------------------------------------
    def _prepare(self, ctx, items, w: int, h: int) -> Passes:
        """Size the framebuffers to (w, h), upload the items' meshes and set the depth-test state."""
        passes = self._passes
        passes.ensure_fbos(w, h)
        for mesh, _ in items:
            upload(ctx, passes, mesh)
        self.width, self.height = w, h
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE | ctx.BLEND)
        return passes

    def render(self, instances, camera: Camera, rgb: bool = True, depth: bool = True, masks: bool = True,
               lights: Lighting | None = None, background: np.ndarray | None = None) -> RenderOutput:
        """Render ``[(key, cam_from_obj), ...]`` (Pose or 4x4, mm) seen by ``camera``. See :class:`RenderOutput`.

        ``lights``: :class:`Lighting` for the RGB pass (default: ambient 0.3 + a point light at the camera).
        ``background``: (H, W, 3) uint8 composited behind the objects (RGB only).
        """
        items = self._check(instances, camera)
        w, h = camera.width, camera.height
        if background is not None:
            background = np.asarray(background)
            if background.shape != (h, w, 3):
                raise InputError(f"background must be ({h}, {w}, 3) to match the camera, got {background.shape}")
            if background.dtype != np.uint8:
                raise InputError(f"background must be uint8, got {background.dtype}")
        if rgb:
            lights = Lighting() if lights is None else lights
            lights.validate()
        with self._current() as ctx:
            passes = self._prepare(ctx, items, w, h)
            proj = projection_from_K(camera.K, w, h, *self._near_far(items))
            fbo = passes.fbo_full if rgb else passes.fbo_geom
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            if rgb:
                passes.draw_full(items, proj, lights)
            else:
                passes.draw_geom(items, proj)
            a = 1 if rgb else 0  # attachment index of z in the bound framebuffer
            inst = np.empty((h, w), dtype=np.int16)
            fbo.read_into(inst, components=1, attachment=a + 1, alignment=1, dtype="i2")
            inst -= 1  # ids are stored +1 so that the cleared value 0 means background
            out_depth = None
            if depth:
                out_depth = np.empty((h, w), dtype=np.float32)
                fbo.read_into(out_depth, components=1, attachment=a, alignment=1, dtype="f4")
            out_rgb = None
            if rgb:
                out_rgb = np.empty((h, w, 3), dtype=np.uint8)
                fbo.read_into(out_rgb, components=3, attachment=0, alignment=1, dtype="f1")
                if background is not None:
                    np.copyto(out_rgb, background, where=(inst < 0)[..., None])
            visib = amodal = None
            if masks:
                visib = [inst == i for i in range(len(items))]
                amodal = passes.amodal(items, proj, w, h)
        return RenderOutput(out_rgb, out_depth, inst, visib, amodal)

    def render_depth(self, instances, camera: Camera) -> np.ndarray:
        """Depth only: (H, W) float32 z in mm, 0 = background."""
        items = self._check(instances, camera)
        w, h = camera.width, camera.height
        with self._current() as ctx:
            passes = self._prepare(ctx, items, w, h)
            proj = projection_from_K(camera.K, w, h, *self._near_far(items))
            fbo = passes.fbo_geom
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            passes.draw_geom(items, proj)
            out = np.empty((h, w), dtype=np.float32)
            fbo.read_into(out, components=1, attachment=0, alignment=1, dtype="f4")
        return out
