"""Reading the one array of a label .npz quickly.

np.load spends most of a small label file's time in zipfile's Python code. The files that
np.savez_compressed writes have one simple shape: a zip whose first local entry is the deflated
<key>.npy, with its CRC in the local header. read_npz_array decodes exactly that shape directly
(CRC checked, like zipfile does) and hands everything else to np.load, so any other archive reads
as np.load reads it and fails as np.load fails.
"""

from __future__ import annotations

import ast
import struct
import zlib
from pathlib import Path

import numpy as np

_LOCAL_HEADER = struct.Struct("<4sHHHHHIIIHH")  # signature .. extra length: 30 bytes
_END_RECORD = struct.Struct("<4sHHHHIIH")  # end of central directory, without its comment: 22 bytes
_NPY_MAGIC = b"\x93NUMPY"
_DEFLATED = 8
_FLAG_ENCRYPTED = 0x1
_FLAG_DATA_DESCRIPTOR = 0x8


class MissingKeyError(KeyError):
    """The archive holds no array under the key asked for; `keys` are those it holds."""

    def __init__(self, key: str, keys: list[str]) -> None:
        super().__init__(key)
        self.keys = keys


def read_npz_array(path: Path, key: str) -> np.ndarray:
    """The array under `key` of the .npz at `path`, as np.load(path)[key] gives it (read-only here).

    Raises what np.load raises for a missing or unreadable file, and MissingKeyError.
    """
    raw = Path(path).read_bytes()
    array = _read_simple(raw, key)
    if array is not None:
        return array
    with np.load(path, allow_pickle=False) as npz:
        if key not in npz.files:
            raise MissingKeyError(key, list(npz.files))
        return npz[key]


def read_single_array_npz(raw: bytes, key: str) -> np.ndarray | None:
    """The array of an archive that holds exactly one entry, `<key>.npy`, in the simple shape; else None.

    For checks that must also know that nothing else is in the archive (a submission file holds 'data'
    only): None means "use np.load and look", never "invalid".
    """
    if len(raw) < _END_RECORD.size:
        return None
    sig, _, _, entries_here, entries, _, _, comment_len = _END_RECORD.unpack_from(raw, len(raw) - _END_RECORD.size)
    if sig != b"PK\x05\x06" or comment_len != 0 or entries_here != 1 or entries != 1:
        return None
    return _read_simple(raw, key)


def _read_simple(raw: bytes, key: str) -> np.ndarray | None:
    if len(raw) < _LOCAL_HEADER.size:
        return None
    sig, _, flags, method, _, _, crc, _, _, name_len, extra_len = _LOCAL_HEADER.unpack_from(raw)
    if sig != b"PK\x03\x04" or method != _DEFLATED or flags & (_FLAG_ENCRYPTED | _FLAG_DATA_DESCRIPTOR):
        return None
    start = _LOCAL_HEADER.size
    if raw[start : start + name_len] != f"{key}.npy".encode():
        return None
    inflater = zlib.decompressobj(-zlib.MAX_WBITS)
    try:
        payload = inflater.decompress(memoryview(raw)[start + name_len + extra_len :])
    except zlib.error:
        return None
    if not inflater.eof or zlib.crc32(payload) != crc:
        return None
    return _parse_npy(payload)


def _parse_npy(payload: bytes) -> np.ndarray | None:
    if payload[:6] != _NPY_MAGIC or len(payload) < 10:
        return None
    major = payload[6]
    if major == 1:
        (header_len,), offset = struct.unpack_from("<H", payload, 8), 10
    elif major in (2, 3):
        (header_len,), offset = struct.unpack_from("<I", payload, 8), 12
    else:
        return None
    try:
        header = ast.literal_eval(payload[offset : offset + header_len].decode("latin1"))
        if not isinstance(header, dict):
            return None
        dtype = np.lib.format.descr_to_dtype(header["descr"])
        shape = tuple(int(s) for s in header["shape"])
        fortran = bool(header["fortran_order"])
    except (ValueError, SyntaxError, KeyError, TypeError):
        return None
    if dtype.hasobject or fortran:
        return None
    count = int(np.prod(shape, dtype=np.int64))
    data_start = offset + header_len
    if len(payload) - data_start != count * dtype.itemsize:
        return None
    return np.frombuffer(payload, dtype=dtype, count=count, offset=data_start).reshape(shape)
