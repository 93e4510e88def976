"""The on-disk cache's .npz files: atomic saves, memory-mapped loads that behave as loaded arrays."""

import mmap
import zipfile

import numpy as np
import pytest

from partpose.data.cache import load_npz, map_npz, save_npz


def _arrays(rng):
    return {"big": rng.normal(size=(300, 70)),  # 168 kB: mapped with map_bytes=65536
            "big_f": np.asfortranarray(rng.integers(0, 9, (200, 90)).astype(np.int32)),
            "small": np.arange(5, dtype=np.int16), "scalar": np.array(3.5), "empty": np.zeros((0, 3))}


def test_mapped_arrays_equal_np_load_and_writes_stay_private(tmp_path):
    a = _arrays(np.random.default_rng(0))
    p = save_npz([tmp_path / "x.npz"], **a)
    before = p.read_bytes()
    z = map_npz(p, map_bytes=65536)
    assert set(z) == set(a)
    for k, v in a.items():
        assert z[k].dtype == v.dtype and z[k].shape == v.shape and np.array_equal(z[k], v), k
    assert z["big_f"].flags.f_contiguous and not isinstance(z["big"], np.memmap)
    assert isinstance(z["big"].base, mmap.mmap) and not isinstance(z["small"].base, mmap.mmap)  # mapped / read
    z["big"][0, 0] = 123.0  # copy-on-write: the array changes, the file does not
    assert z["big"][0, 0] == 123.0 and p.read_bytes() == before
    assert map_npz(p, map_bytes=65536)["big"][0, 0] == a["big"][0, 0]
    assert all(np.array_equal(v, a[k]) for k, v in map_npz(p).items())  # default floor: all read


def test_compressed_members_are_read(tmp_path):
    a = _arrays(np.random.default_rng(1))
    np.savez_compressed(tmp_path / "c.npz", **a)
    z = map_npz(tmp_path / "c.npz")
    assert all(np.array_equal(z[k], v) for k, v in a.items()) and len(z) == 5


def test_damaged_file_raises_and_load_npz_skips_it(tmp_path):
    a = _arrays(np.random.default_rng(2))
    p = save_npz([tmp_path / "d.npz"], **a)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])  # truncated: no central directory
    with pytest.raises((zipfile.BadZipFile, ValueError, OSError)):
        map_npz(p, map_bytes=65536)
    good = save_npz([tmp_path / "good.npz"], **a)
    got = load_npz([p, good], ("big", "small"))  # the damaged one skipped, the next one used
    assert got is not None and np.array_equal(got["big"], a["big"])
    assert load_npz([p], ("big",)) is None
    assert load_npz([good], ("missing",)) is None
