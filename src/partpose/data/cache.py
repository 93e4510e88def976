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
    """The arrays of the first of ``paths`` that exists and holds every one of ``keys`` (``map_npz``); a
    damaged or incomplete file is skipped (the caller rebuilds it), never half-used."""
    for p in paths:
        if not p.exists():
            continue
        try:
            z = map_npz(p)
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):  # damaged: the caller rebuilds
            continue
        if all(k in z for k in keys):
            return z
    return None


def map_npz(path: Path, map_bytes: int = 4 << 20) -> dict[str, np.ndarray]:
    """Every array of the .npz ``path``: the stored (uncompressed, as ``save_npz`` writes) ones of at least
    ``map_bytes`` memory-mapped copy-on-write -- pages are read when touched and a write stays private, so they
    behave as loaded arrays --, the rest read. A cold ``partpose predict`` read 8 viewpoint models (22 MB each, a
    few views used) in 0.22 s with ``np.load``. A file with a mapped member keeps one file descriptor open while its
    arrays live (hence the size floor: one per viewpoint model, not one per cache file). Raises ``ValueError`` /
    ``zipfile.BadZipFile`` / ``OSError`` on a damaged file. Unlike ``np.load`` the mapped members' CRCs are not
    checked (the files are written atomically)."""
    import mmap

    out: dict[str, np.ndarray] = {}
    with open(path, "rb") as f, zipfile.ZipFile(f) as zf:
        buf = None
        for info in zf.infolist():
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if info.compress_type != zipfile.ZIP_STORED or info.file_size < map_bytes:
                with zf.open(info) as m:
                    out[name] = np.lib.format.read_array(m, allow_pickle=False)
                continue
            f.seek(info.header_offset)
            head = f.read(30)
            if len(head) != 30 or head[:4] != b"PK\x03\x04":
                raise zipfile.BadZipFile(f"{path}: bad local header of {info.filename}")
            start = info.header_offset + 30 + int.from_bytes(head[26:28], "little") + int.from_bytes(head[28:30], "little")
            f.seek(start)
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(f)
            if dtype.hasobject:
                raise ValueError(f"{path}: {name} holds Python objects")
            offset = f.tell()
            if offset + int(np.prod(shape)) * dtype.itemsize > start + info.file_size:
                raise ValueError(f"{path}: {name} runs past its member (damaged)")
            if buf is None:
                buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY)
            out[name] = np.ndarray(shape, dtype, buffer=buf, offset=offset, order="F" if fortran else "C")
    return out
