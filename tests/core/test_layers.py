"""The import graph runs one way: each module imports only from its own layer or the layers below it.

Every import counts, the lazy ones inside functions and those under TYPE_CHECKING included: a lazy import
against the layers is still a dependency, only a hidden one.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# Lowest first. A module belongs to the first prefix that names it (the longest prefixes are listed where a
# package's modules sit in different layers).
LAYERS: tuple[tuple[str, ...], ...] = (
    (
        "lptpipe.errors", "lptpipe.paths", "lptpipe.atomic", "lptpipe.locks", "lptpipe.timestamps",
        "lptpipe.overrides", "lptpipe.config_files", "lptpipe.device",
    ),
    ("lptpipe.geometry", "lptpipe.data", "lptpipe.taxonomy", "lptpipe.label_space", "lptpipe.panoptic_image"),
    ("lptpipe.model", "lptpipe.tracking", "lptpipe.evaluation", "lptpipe.submission", "lptpipe.render"),
    ("lptpipe.inference",),
    ("lptpipe.training",),
    ("lptpipe.pipeline",),
    ("lptpipe_stages",),
    ("lptpipe.workdir",),
    ("lptpipe.commands", "lptpipe.cli", "lptpipe.__main__"),
)


def layer_of(module: str) -> int | None:
    if module == "lptpipe":  # the package itself holds only its version
        return 0
    for rank, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if module == prefix or module.startswith(prefix + "."):
                return rank
    return None


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] == "stages":  # installed as lptpipe_stages (pyproject.toml's package-dir)
        parts[0] = "lptpipe_stages"
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            # `from lptpipe import x` imports the module lptpipe.x where there is one
            found += [(node.lineno, f"{target}.{alias.name}") for alias in node.names]
    return found


def source_files() -> list[Path]:
    return sorted(p for folder in ("lptpipe", "stages") for p in (ROOT / folder).rglob("*.py"))


def test_every_module_has_a_layer():
    unplaced = [module_name(p) for p in source_files() if layer_of(module_name(p)) is None]
    assert not unplaced, f"modules in no layer of LAYERS: {unplaced}"


def test_no_import_runs_against_the_layers():
    against = []
    for path in source_files():
        own = layer_of(module_name(path))
        for line, target in imported_modules(path):
            rank = layer_of(target)
            if rank is None and "." in target:
                rank = layer_of(target.rpartition(".")[0])  # `from lptpipe.x import Name`
            if rank is not None and own is not None and rank > own:
                against.append(f"{path.relative_to(ROOT)}:{line} imports {target} ({LAYERS[rank][0]}'s layer)")
    assert not against, "imports against the layer order:\n" + "\n".join(against)


def test_the_check_sees_a_violation(tmp_path):
    # The walk must find imports inside functions and under TYPE_CHECKING, where a layer is easiest to break.
    module = tmp_path / "lptpipe" / "model" / "bad.py"
    module.parent.mkdir(parents=True)
    module.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from lptpipe.pipeline.stage import Stage\n"
        "def f():\n    from lptpipe_stages import STAGES\n",
        encoding="utf-8",
    )
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        targets = [t for _, t in imported_modules(module)]
        assert module_name(module) == "lptpipe.model.bad"
    finally:
        ROOT = saved
    assert "lptpipe.pipeline.stage.Stage" in targets and "lptpipe_stages.STAGES" in targets
    assert layer_of("lptpipe.pipeline.stage") > layer_of("lptpipe.model.bad")
    assert layer_of("lptpipe_stages") > layer_of("lptpipe.model")


def package_of(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_no_two_packages_of_a_layer_import_each_other():
    edges: set[tuple[str, str]] = set()
    for path in source_files():
        source = package_of(module_name(path))
        for _, target in imported_modules(path):
            if layer_of(target) is None and layer_of(target.rpartition(".")[0]) is None:
                continue
            edges.add((source, package_of(target)))
    mutual = sorted((a, b) for a, b in edges if a < b and (b, a) in edges)
    assert not mutual, f"packages that import each other: {mutual}"


def test_every_package_is_installed():
    # pyproject.toml lists its packages by hand (package-dir maps stages/ and manifests/), so a new folder must
    # be added there too, or an installed (not editable) lptpipe would lack it.
    with open(ROOT / "pyproject.toml", "rb") as f:
        listed = set(tomllib.load(f)["tool"]["setuptools"]["packages"])
    found = {module_name(p.parent / "__init__.py") for p in (ROOT / "lptpipe").rglob("__init__.py")}
    assert found | {"lptpipe_stages", "lptpipe_manifests"} == listed
