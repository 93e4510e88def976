"""The on-disk caches of the registration's model-side work: PPF tables and surface samples, keyed by the geometry,
rebuilt when the model changes or the file is damaged, never used half-read."""

from dataclasses import replace

import numpy as np
import pytest
from reg_helpers import l_part

from partpose.estimators.coarse.registration.ppf import PpfConfig, PpfModel, cached_table

CFG = PpfConfig(dist_step_frac_d=0.07, model_voxel_frac_d=0.07)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PARTPOSE_CACHE", str(tmp_path))
    return tmp_path


def _same(a: PpfModel, b: PpfModel) -> bool:
    return all(np.array_equal(a.arrays()[k], b.arrays()[k]) for k in PpfModel.ARRAYS)


def test_a_cached_table_equals_the_built_one_and_votes_the_same(cache):
    part = l_part()
    pts, nrm = part.sample_surface(3000, seed=0)
    built = cached_table(part, pts, nrm, CFG)
    files = list((cache / "ppf").glob("*.npz"))
    assert len(files) == 1
    loaded = cached_table(part, pts, nrm, CFG)
    assert loaded is not built and _same(built, loaded) and loaded.d_step == built.d_step
    # the table found again: the model's own points vote for the identity
    rng = np.random.default_rng(0)
    Ra, ta, va = built.match_arrays(built.points, built.normals, 40, np.random.default_rng(0))
    Rb, tb, vb = loaded.match_arrays(loaded.points, loaded.normals, 40, rng)
    assert np.array_equal(va, vb) and np.allclose(Ra, Rb) and np.allclose(ta, tb)


def test_the_cache_is_rebuilt_when_the_model_or_the_config_changes(cache):
    part = l_part()
    pts, nrm = part.sample_surface(3000, seed=0)
    cached_table(part, pts, nrm, CFG)
    v = np.array(part.vertices, copy=True)
    v[0] += 5.0  # one vertex moved: another geometry
    moved = replace(part, vertices=v)
    assert moved.content_key != part.content_key
    cached_table(moved, pts, nrm, CFG)
    cached_table(part, pts, nrm, PpfConfig(dist_step_frac_d=0.05, model_voxel_frac_d=0.07))
    assert len(list((cache / "ppf").glob("*.npz"))) == 3


@pytest.mark.parametrize("damage", ["truncated", "garbage", "inconsistent"])
def test_a_damaged_cache_file_is_rebuilt_never_used(cache, damage):
    part = l_part()
    pts, nrm = part.sample_surface(3000, seed=0)
    built = cached_table(part, pts, nrm, CFG)
    (f,) = (cache / "ppf").glob("*.npz")
    if damage == "truncated":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    elif damage == "garbage":
        f.write_bytes(b"not a zip file at all")
    else:  # a readable file whose table points past its model points
        a = built.arrays()
        a["ref"] = a["ref"] + len(a["points"])
        np.savez(f, **a)
    again = cached_table(part, pts, nrm, CFG)
    assert _same(built, again)
    assert _same(built, cached_table(part, pts, nrm, CFG))  # and the rebuilt file is good again


def test_surface_samples_are_cached_by_geometry_count_and_seed(cache):
    part = l_part()
    a, na = part.sample_surface(500, seed=3)
    b, nb = part.sample_surface(500, seed=3)
    assert np.array_equal(a, b) and np.array_equal(na, nb)
    assert not np.array_equal(a, part.sample_surface(500, seed=4)[0])
    assert len(part.sample_surface(400, seed=3)[0]) == 400
    assert len(list((cache / "meshes").glob("*.surface-*.npz"))) == 3
    # every sample lies on the part (within its bounding box) and the normals are unit
    lo, hi = np.min(part.vertices, 0), np.max(part.vertices, 0)
    assert np.all(a >= lo - 1e-6) and np.all(a <= hi + 1e-6) and np.allclose(np.linalg.norm(na, axis=1), 1.0)
