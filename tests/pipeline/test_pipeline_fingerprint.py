"""Fingerprints and raw-input digests."""

from __future__ import annotations

import hashlib
import os

import pytest

from lptpipe.errors import ConfigError, DatasetError
from lptpipe.pipeline.fingerprint import DigestCache, canonical_json, inputs_digest, stage_fingerprint

BASE = {"name": "project", "version": "1", "params": {"height": 32, "fov": 11.335, "on": True},
        "upstream": {"accumulate": "a" * 64}, "raw_inputs_digest": inputs_digest(["b" * 64])}


def test_canonical_json_does_not_depend_on_key_order_and_keeps_types_apart():
    assert canonical_json({"b": 1, "a": [1.0, "x", None]}) == canonical_json({"a": [1.0, "x", None], "b": 1})
    assert canonical_json({"a": 1}) != canonical_json({"a": 1.0}) != canonical_json({"a": True})
    with pytest.raises(ConfigError, match="finite"):
        canonical_json({"a": float("nan")})


@pytest.mark.parametrize(
    "change",
    [
        {"name": "infer"},
        {"version": "2"},
        {"params": {"height": 64, "fov": 11.335, "on": True}},
        {"params": {"height": 32, "fov": 11.335, "on": False}},
        {"params": {"height": 32.0, "fov": 11.335, "on": True}},
        {"upstream": {"accumulate": "c" * 64}},
        {"upstream": {}},
        {"raw_inputs_digest": inputs_digest(["b" * 64, "b" * 64])},
        {"raw_inputs_digest": inputs_digest([])},
    ],
)
def test_every_component_changes_the_fingerprint(change):
    base = stage_fingerprint(**BASE)
    assert len(base) == 64 and int(base, 16) >= 0
    assert stage_fingerprint(**{**BASE, **change}) != base


def test_fingerprint_is_stable_over_parameter_order():
    reordered = {**BASE, "params": {"on": True, "fov": 11.335, "height": 32}}
    assert stage_fingerprint(**reordered) == stage_fingerprint(**BASE)


def test_inputs_digest_depends_on_order():
    assert inputs_digest(["a" * 64, "b" * 64]) != inputs_digest(["b" * 64, "a" * 64])


def test_digest_cache_hashes_each_file_once_and_rehashes_a_rewritten_one(tmp_path):
    table = tmp_path / "sample_data.json"
    table.write_bytes(b"x" * 300_000)
    cache = DigestCache()
    first = cache.digest(table)
    assert first == hashlib.sha256(b"x" * 300_000).hexdigest()
    for _ in range(5):
        assert cache.digest(table) == first
        assert cache.digest(os.path.relpath(table)) == first
    assert (cache.files_hashed, cache.bytes_hashed) == (1, 300_000)
    table.write_bytes(b"y" * 300_000)
    os.utime(table, ns=(1, 10**9))  # a rewrite with another mtime
    assert cache.digest(table) == hashlib.sha256(b"y" * 300_000).hexdigest()
    assert cache.files_hashed == 2
    copy = tmp_path / "copy.json"
    copy.write_bytes(b"y" * 300_000)
    assert cache.digest(copy) == cache.digest(table)  # content, not path


def test_digest_cache_errors_name_the_file(tmp_path):
    cache = DigestCache()
    with pytest.raises(DatasetError, match="raw input file not found") as info:
        cache.digest(tmp_path / "scan.pcd.bin")
    assert info.value.path == tmp_path / "scan.pcd.bin"
    with pytest.raises(DatasetError, match="not a regular file"):
        cache.digest(tmp_path)
