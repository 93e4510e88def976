"""``--ray``: the same units as Ray actor tasks (local instance, 2 CPUs) give the local-worker dataset byte for byte."""

from __future__ import annotations

from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="ray is not installed (optional extra: pip install 'ray==2.60.0')")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_ray_equals_local_workers(two_parts, tmp_path):
    from partpose.synth.engine import SynthSettings, generate

    s = SynthSettings(width=96, height=72, images_per_scene=2, distance_mm=(450.0, 900.0), render_faces=1500)
    a, b = tmp_path / "local", tmp_path / "ray"
    assert generate(two_parts, a, 5, s, progress=False).made == 5
    assert generate(two_parts, b, 5, s, progress=False, stop_after=2).made == 2  # interrupted, resumed with Ray
    rep = generate(two_parts, b, 5, s, workers=2, progress=False, ray_address="local")
    assert rep.made == 3 and rep.skipped == 2
    assert not ray.is_initialized()  # the local instance was shut down
    fa, fb = _files(a), _files(b)
    assert sorted(fa) == sorted(fb) and len([k for k in fa if "/rgb/" in k]) == 5
    assert fa == fb
