"""The fast .npz reader: the same arrays as np.load where it applies, np.load's own behaviour elsewhere."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from lptpipe.data.npz import MissingKeyError, _read_simple, read_npz_array


@pytest.mark.parametrize("array", [
    np.arange(35_000, dtype=np.uint16) % 17_000,
    np.array([], dtype=np.uint16),
    np.array([3, -1, 7], dtype=np.int32),
    np.arange(12, dtype=">u2").reshape(3, 4),
    np.zeros(5, dtype=np.float32),
])
def test_savez_compressed_files_take_the_fast_path_and_match_np_load(tmp_path, array) -> None:
    path = tmp_path / "x.npz"
    np.savez_compressed(path, data=array)
    assert _read_simple(path.read_bytes(), "data") is not None
    got = read_npz_array(path, "data")
    with np.load(path) as npz:
        want = npz["data"]
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got, want)


def test_other_archives_are_read_by_np_load(tmp_path) -> None:
    stored = tmp_path / "stored.npz"
    np.savez(stored, data=np.arange(4, dtype=np.uint16))
    assert _read_simple(stored.read_bytes(), "data") is None
    np.testing.assert_array_equal(read_npz_array(stored, "data"), np.arange(4))
    second = tmp_path / "second.npz"
    np.savez_compressed(second, other=np.ones(2), data=np.arange(3, dtype=np.uint16))
    assert _read_simple(second.read_bytes(), "data") is None
    np.testing.assert_array_equal(read_npz_array(second, "data"), np.arange(3))


def test_missing_key_lists_the_keys(tmp_path) -> None:
    path = tmp_path / "k.npz"
    np.savez_compressed(path, labels=np.ones(2), more=np.ones(1))
    with pytest.raises(MissingKeyError) as err:
        read_npz_array(path, "data")
    assert err.value.keys == ["labels", "more"]


def test_corrupt_data_fails_like_np_load(tmp_path) -> None:
    path = tmp_path / "c.npz"
    np.savez_compressed(path, data=np.arange(20_000, dtype=np.uint16))
    raw = bytearray(path.read_bytes())
    raw[200] ^= 0xFF  # inside the deflated stream: bad data or a CRC mismatch
    path.write_bytes(bytes(raw))
    assert _read_simple(bytes(raw), "data") is None
    with pytest.raises(zipfile.BadZipFile, match="Bad CRC-32"):
        read_npz_array(path, "data")
