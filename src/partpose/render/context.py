"""One renderer's OpenGL context: a standalone moderngl EGL context, current only while that renderer works.

EGL has one *current* context per thread, and every GL call (moderngl's included) acts on the current context,
not on the one that created the object it names. A context left current by one renderer would receive the next
renderer's uploads and draws, where that renderer's object names mean other objects or nothing: a silent wrong
image. So every renderer entry point that touches GL runs inside :meth:`GLContext.scope`, which makes this
context current and, on leaving, current no more (``eglMakeCurrent(EGL_NO_CONTEXT)``). Consequences: any number
of renderers can take turns in one thread; a renderer may move to another thread between calls (one thread at
a time: a context is current in at most one thread, and a second thread's bind fails silently in EGL); a
released context is destroyed at once (EGL defers destroying a context while it is current).

Fork: Mesa's EGL state does not survive ``fork`` (a new context in the child hangs), so a context created in a
parent process is refused in a forked child with an InputError.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

from partpose.errors import InputError


class GLContext:
    """Lazily created standalone EGL context owned by one process (none until the first :meth:`scope`)."""

    def __init__(self):
        self._ctx = None
        self._pid = None
        self._depth = 0  # nested scopes of this context in the thread using it; only the outermost unbinds

    @property
    def created(self) -> bool:
        """True when a context exists and belongs to this process."""
        return self._ctx is not None and self._pid == os.getpid()

    @contextmanager
    def scope(self) -> Iterator:
        """``with gl.scope() as ctx``: the ``moderngl.Context`` (created on first use), current in this thread
        for the duration of the block."""
        ctx = self._bind()
        self._depth += 1
        try:
            yield ctx
        finally:
            self._depth -= 1
            if self._depth == 0:
                ctx.__exit__(None, None, None)  # glcontext's EGL backend: eglMakeCurrent(..., EGL_NO_CONTEXT)

    def _bind(self):
        if self.created:
            self._ctx.__enter__()  # eglMakeCurrent(dpy, EGL_NO_SURFACE, EGL_NO_SURFACE, ctx)
            return self._ctx
        if self._ctx is not None:
            raise InputError(
                "this Renderer's GL context was created in the parent process before fork; create Renderers "
                "(or render for the first time) inside each worker, or use the 'spawn' start method"
            )
        import moderngl

        try:
            ctx = moderngl.create_standalone_context(backend="egl")  # created current
        except Exception as e:  # noqa: BLE001 - report the driver problem in one line
            raise InputError(f"could not create an EGL OpenGL context ({type(e).__name__}: {e})") from None
        self._ctx, self._pid = ctx, os.getpid()
        return ctx

    def release(self) -> None:
        """Destroy the context (all its GL objects with it); a later :meth:`scope` creates a new one."""
        if self.created:
            self._ctx.release()
        self._ctx = None
        self._pid = None
        self._depth = 0
