"""Stage fingerprints and the content digests of raw input files.

fingerprint = sha256 over a canonical JSON of (stage name, code version, effective parameters,
upstream fingerprints, digest of the raw inputs' content digests in listed order). Paths do not
enter it, so moving the dataset root does not make outputs stale, but reordering inputs does.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

from lptpipe.errors import ConfigError, DatasetError

FINGERPRINT_FORMAT = "lptpipe-stage-fingerprint/1"


def canonical_json(value: Any) -> str:
    """One spelling per value: sorted keys, no spaces, floats as Python's shortest repr, no NaN."""
    try:
        return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"cannot serialise {value!r} canonically ({e}); parameters must be finite "
                          "numbers, bools, strings, lists or tables") from None


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


class DigestCache:
    """sha256 of file contents, memoised by (absolute path, size, mtime_ns): each file is read once
    per cache, however many scenes or stages list it; a rewritten file is hashed again."""

    def __init__(self) -> None:
        self._memo: dict[tuple[str, int, int], str] = {}
        self.files_hashed = 0
        self.bytes_hashed = 0

    def digest(self, path: str | os.PathLike[str]) -> str:
        absolute = os.path.abspath(path)
        try:
            st = os.stat(absolute)
        except FileNotFoundError:
            raise DatasetError(absolute, "raw input file not found") from None
        except OSError as e:
            raise DatasetError(absolute, f"cannot read raw input ({e.strerror})") from None
        if not os.path.isfile(absolute):
            raise DatasetError(absolute, "raw input is not a regular file")
        key = (absolute, st.st_size, st.st_mtime_ns)
        found = self._memo.get(key)
        if found is not None:
            return found
        try:
            with open(absolute, "rb") as f:
                digest = hashlib.file_digest(f, "sha256").hexdigest()
        except OSError as e:
            raise DatasetError(absolute, f"cannot read raw input ({e.strerror})") from None
        self._memo[key] = digest
        self.files_hashed += 1
        self.bytes_hashed += st.st_size
        return digest


def inputs_digest(digests: Sequence[str]) -> str:
    """One digest for an ordered list of file digests."""
    return sha256_text(canonical_json(list(digests)))


def stage_fingerprint(
    name: str,
    version: str,
    params: Mapping[str, Any],
    upstream: Mapping[str, str],
    raw_inputs_digest: str,
) -> str:
    """The fingerprint of one stage of one scene; `upstream` maps upstream stage name -> fingerprint."""
    payload = {
        "format": FINGERPRINT_FORMAT,
        "stage": name,
        "version": version,
        "params": dict(params),
        "upstream": dict(upstream),
        "inputs": raw_inputs_digest,
    }
    return sha256_text(canonical_json(payload))

