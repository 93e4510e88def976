"""Where derived per-model data is cached (parsed meshes here; viewpoint models in ``render/viewpoints.py``):
beside the model file in ``<models>/.partpose/`` when that folder is writable, else the user cache
(``$PARTPOSE_CACHE``, or ``$XDG_CACHE_HOME/partpose``, default ``~/.cache/partpose``). Writes are atomic."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np


def user_cache_dir() -> Path:
    """``$PARTPOSE_CACHE`` or ``$XDG_CACHE_HOME/partpose`` (default ``~/.cache/partpose``)."""
    env = os.environ.get("PARTPOSE_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "partpose"


def cache_paths(model_path: Path | None, kind: str, name: str) -> list[Path]:
    """Candidate files for ``name``, preferred first: ``$PARTPOSE_CACHE/<kind>/`` alone when set; else beside the
    model (``<models>/.partpose/``), then the user cache's ``<kind>/``."""
    if os.environ.get("PARTPOSE_CACHE"):
        return [user_cache_dir() / kind / name]
    out = [Path(model_path).parent / ".partpose" / name] if model_path is not None else []
    return out + [user_cache_dir() / kind / name]


def save_npz(paths: list[Path], **arrays) -> Path | None:
    """``arrays`` into the first of ``paths`` that can be written (atomically: a reader never sees half a file);
    None when none can."""
    for p in paths:
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp.npz")
            np.savez(tmp, **arrays)
            os.replace(tmp, p)
            return p
        except OSError:
            continue
    return None


def load_npz(paths: list[Path], keys: tuple[str, ...]) -> dict | None:
    """The arrays of the first of ``paths`` that exists and holds every one of ``keys`` (loaded into memory); a
    damaged or incomplete file is skipped (the caller rebuilds it), never half-used."""
    for p in paths:
        if not p.exists():
            continue
        try:
            with np.load(p, allow_pickle=False) as z:
                if all(k in z.files for k in keys):
                    return {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):  # damaged: the caller rebuilds
            continue
    return None
