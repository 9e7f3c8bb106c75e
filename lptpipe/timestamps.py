"""The one timestamp format lptpipe records (manifests, run.json, lock holders): UTC, milliseconds, a 'Z'."""

from __future__ import annotations

from datetime import UTC, datetime


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
