"""A readable report of submission problems, grouped by kind, for the commands that validate."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from lptpipe.submission.validator import Problem


def _shown(path: Path, results: Path) -> str:
    try:
        relative = path.relative_to(results)
    except ValueError:
        return str(path)
    return str(path) if relative == Path() else str(relative)  # the folder itself: not "."


def render_problems(problems: Sequence[Problem], results: Path, split: str) -> str:
    groups: dict[str, list[Problem]] = {}
    for p in problems:
        groups.setdefault(p.kind, []).append(p)
    files = len({p.path for p in problems})
    lines = [f"submission invalid: {len(problems)} problems in {files} files ({split}, {results})"]
    for kind, items in groups.items():
        lines.append(f"{kind} ({len(items)}):")
        lines.extend(f"  {_shown(p.path, Path(results))}: {p.message}" for p in items)
    return "\n".join(lines)
