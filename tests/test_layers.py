"""No import runs back up a layer: every ``fite`` module imports only its own package or lower layers.

Layers, low to high (a module may import its own package and any lower layer; two different
packages of one layer are independent and may not import each other, except in the top layer):

0. ``fite.errors``
1. ``fite`` (the package root: the version), ``fite._util``, ``fite.runtime``
2. ``fite.geometry``: sampling, occupancy, mesh topology and normals, KD-trees, rasteriser, Poisson
3. ``fite.body``
4. ``fite.viz``: pictures of plain arrays; below the stages because stage 0 writes PNG slices with it
5. ``fite.motion``, ``fite.posmap``, ``fite.data``
6. ``fite.skinning`` (stage 0)
7. ``fite.eval``
8. ``fite.template`` (stage 1)
9. ``fite.avatar`` (stage 2)
10. ``fite.synth``: the synthetic-data generator (bodies, motions, garments, scanner, pictures)
11. top: ``fite.cli``, ``fite.config``, ``fite.demo``, ``fite.testing``, ``fite.machine``,
    ``fite.__main__``, ``fite.api`` (re-exported lazily by the package root) and every CLI module
    (``*.commands`` and ``*.commands.*``); they may import anything.

Imports are read with ``ast`` (nothing is imported); imports inside functions count too.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

LAYERS: tuple[tuple[str, ...], ...] = (
    ("fite.errors",),
    ("fite", "fite._util", "fite.runtime"),
    ("fite.geometry",),
    ("fite.body",),
    ("fite.viz",),
    ("fite.motion", "fite.posmap", "fite.data"),
    ("fite.skinning",),
    ("fite.eval",),
    ("fite.template",),
    ("fite.avatar",),
    ("fite.synth",),
    ("fite.cli", "fite.config", "fite.demo", "fite.testing", "fite.machine", "fite.__main__",
     "fite.viewer", "fite.api"),
)
TOP = len(LAYERS) - 1

Imports = Mapping[str, Iterable[tuple[str, int]]]


def package_of(module: str) -> str:
    """``fite.X`` for any module under ``fite.X``; ``fite`` for the package root itself."""
    parts = module.split(".")
    return ".".join(parts[:2])


def is_command(module: str) -> bool:
    """CLI modules (a ``commands`` module or any module of a ``commands`` package) sit in the top layer
    wherever they live."""
    return "commands" in module.split(".")[1:]


def layer_of(module: str) -> int:
    """Layer index of a module (``LAYERS``); KeyError names a package missing from the table."""
    if is_command(module):
        return TOP
    package = package_of(module)
    for rank, names in enumerate(LAYERS):
        if package in names:
            return rank
    raise KeyError(f"{module}: package {package} has no layer; add it to LAYERS in {__file__}")


def module_name(path: Path, src: Path) -> str:
    """Dotted module name of a file under ``src`` (``pkg/__init__.py`` is ``pkg``)."""
    parts = list(path.relative_to(src).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _targets(node: ast.AST, module: str, is_package: bool, known: set[str]) -> list[str]:
    """The ``fite`` modules one import statement names (``from a import b`` is ``a.b`` if a module)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    assert isinstance(node, ast.ImportFrom)
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        stem = ".".join(base + ([node.module] if node.module else []))
    else:
        stem = node.module or ""
    names = [f"{stem}.{a.name}" if f"{stem}.{a.name}" in known else stem for a in node.names]
    return list(dict.fromkeys(names))


def lazy_imports(tree: ast.Module) -> list[tuple[str, int]]:
    """The modules a package's lazy export table (``_LAZY = {name: "fite.x.y"}``, ``fite._util.lazy``)
    names: each is imported on first use, so it counts as an import of the package."""
    out = []
    for node in tree.body:
        if (isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_LAZY" for t in node.targets)
                and isinstance(node.value, ast.Dict)):
            out += [(v.value, v.lineno) for v in node.value.values
                    if isinstance(v, ast.Constant) and isinstance(v.value, str)]
    return out


def collect_imports(src: Path = SRC) -> dict[str, list[tuple[str, int]]]:
    """``{module: [(imported fite module, line), ...]}`` for every module of ``src/fite``."""
    files = sorted((src / "fite").rglob("*.py"))
    known = {module_name(p, src) for p in files}
    table: dict[str, list[tuple[str, int]]] = {}
    for path in files:
        module = module_name(path, src)
        found: list[tuple[str, int]] = []
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                targets = _targets(node, module, path.name == "__init__.py", known)
                found += [(t, node.lineno) for t in targets if t == "fite" or t.startswith("fite.")]
        found += lazy_imports(tree)
        table[module] = found
    return table


ROOT_MAY_IMPORT = ("fite.api", "fite._util.lazy")
"""What the package root may name beyond its layer: its lazy table (``fite._util.lazy``) re-exports the
Python API (``fite.load_run``), which loads only when read."""


def is_upward(source: str, target: str) -> bool:
    """True when ``source`` may not import ``target``: a higher layer, or a sibling package of its layer."""
    if package_of(source) == package_of(target) or (source == "fite" and target in ROOT_MAY_IMPORT):
        return False
    low, high = layer_of(source), layer_of(target)
    return high > low or (high == low and low != TOP)


def violations(imports: Imports) -> list[str]:
    """One line per import that runs back up: ``module:line imports target (layer a -> b)``."""
    out = []
    for source, targets in sorted(imports.items()):
        for target, line in targets:
            if is_upward(source, target):
                out.append(f"{source}:{line} imports {target} "
                           f"(layer {layer_of(source)} -> {layer_of(target)})")
    return out


def test_every_package_has_a_layer() -> None:
    """A new package must be placed in ``LAYERS`` explicitly (layer_of raises otherwise)."""
    for module in collect_imports():
        layer_of(module)


def test_no_import_runs_back_up() -> None:
    """The real source tree: no module imports a higher layer or a sibling package of its layer."""
    bad = violations(collect_imports())
    assert not bad, "imports that run back up a layer:\n" + "\n".join(bad)


def test_checker_flags_an_upward_import_and_allows_a_downward_one() -> None:
    """The checker itself, on a fake import table: one upward, one sibling, allowed ones."""
    fake = {
        "fite.geometry.mesh": [("fite.avatar.model", 7), ("fite.errors", 3)],
        "fite.avatar.model": [("fite.geometry.mesh", 1), ("fite.avatar.io", 2)],
        "fite.data.frame": [("fite.motion.bvh", 4)],
        "fite.skinning.commands": [("fite.config", 9)],
        "fite.cli": [("fite.demo.pipeline", 5)],
    }
    assert violations(fake) == [
        "fite.data.frame:4 imports fite.motion.bvh (layer 5 -> 5)",
        "fite.geometry.mesh:7 imports fite.avatar.model (layer 2 -> 9)",
    ]


def test_collect_imports_reads_function_level_and_relative_imports(tmp_path: Path) -> None:
    """Imports inside functions and relative imports are found and resolved to module names."""
    pkg = tmp_path / "fite" / "geometry"
    pkg.mkdir(parents=True)
    (tmp_path / "fite" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("from . import mesh\n")
    (pkg / "mesh.py").write_text("def f():\n    from fite.avatar import model\n    return model\n")
    (tmp_path / "fite" / "avatar").mkdir()
    (tmp_path / "fite" / "avatar" / "__init__.py").write_text("")
    (tmp_path / "fite" / "avatar" / "model.py").write_text("from ..geometry.mesh import f\n")
    table = collect_imports(tmp_path)
    assert table["fite.geometry"] == [("fite.geometry.mesh", 1)]
    assert table["fite.geometry.mesh"] == [("fite.avatar.model", 2)]
    assert table["fite.avatar.model"] == [("fite.geometry.mesh", 1)]
    assert violations(table) == ["fite.geometry.mesh:2 imports fite.avatar.model (layer 2 -> 9)"]


def test_collect_imports_reads_lazy_export_tables(tmp_path: Path) -> None:
    """A package's ``_LAZY`` table counts as imports of the modules it names."""
    pkg = tmp_path / "fite" / "geometry"
    pkg.mkdir(parents=True)
    (tmp_path / "fite" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text('_LAZY = {\n    "Model": "fite.avatar.model",\n}\n')
    table = collect_imports(tmp_path)
    assert table["fite.geometry"] == [("fite.avatar.model", 2)]
    assert violations(table) == ["fite.geometry:2 imports fite.avatar.model (layer 2 -> 9)"]
