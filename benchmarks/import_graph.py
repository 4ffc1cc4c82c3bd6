"""The package-level import graph of ``fite`` as a PNG: one node per sub-package, red edges run back up.

Usage: ``python benchmarks/import_graph.py OUT.png [--src SRC]``, where ``SRC`` holds ``fite/``
(default this checkout's ``src``; a ``git archive`` of an older commit works the same). The layer
order and the checker are those of ``tests/test_layers.py`` (loaded by path, so they stay one).
Nodes sit in rows by layer, lowest at the bottom; every CLI module (``*.commands``, ``*.commands.*``)
is drawn as one node ``commands`` in the top layer. Prints the upward imports and their count.
"""

from __future__ import annotations

import argparse
import importlib.util
from collections import defaultdict
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = "commands"


def _layers_module() -> ModuleType:
    """``tests/test_layers.py``, loaded by path (the tests are not a package)."""
    spec = importlib.util.spec_from_file_location("fite_test_layers", ROOT / "tests" / "test_layers.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def package_edges(src: Path) -> tuple[dict[tuple[str, str], bool], dict[str, int], list[str]]:
    """Package-level edges (``{(a, b): upward}``), each node's layer, and the upward imports."""
    lay = _layers_module()
    table = lay.collect_imports(src)
    bad = lay.violations(table)

    def node(module: str) -> str:
        return COMMANDS if lay.is_command(module) else lay.package_of(module)

    edges: dict[tuple[str, str], bool] = defaultdict(bool)
    layer = {}
    for source, targets in table.items():
        layer[node(source)] = lay.layer_of(source)
        for target, _ in targets:
            a, b = node(source), node(target)
            layer[b] = lay.layer_of(target)
            if a != b:
                edges[(a, b)] |= lay.is_upward(source, target)
    return dict(edges), layer, bad


def draw(edges: dict[tuple[str, str], bool], layer: dict[str, int], title: str, out: Path) -> None:
    """Rows by layer (lowest at the bottom), black edges downward, red edges that run back up."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import networkx as nx

    g = nx.DiGraph()
    g.add_nodes_from(layer)
    g.add_edges_from(edges)
    rows: dict[int, list[str]] = defaultdict(list)
    for name in sorted(layer):
        rows[layer[name]].append(name)
    pos = {}
    for rank, names in rows.items():
        for i, name in enumerate(names):
            pos[name] = ((i - (len(names) - 1) / 2) * 2.2 + 0.35 * (rank % 2), rank * 1.0)
    up = [e for e, bad in edges.items() if bad]
    down = [e for e, bad in edges.items() if not bad]
    fig, ax = plt.subplots(figsize=(11, 12))
    nx.draw_networkx_nodes(g, pos, ax=ax, node_size=2600, node_color="#dde6f3", edgecolors="#334")
    nx.draw_networkx_labels(g, pos, ax=ax, labels={n: n.removeprefix("fite.") for n in g}, font_size=8)
    common = dict(ax=ax, arrows=True, arrowsize=12, node_size=2600, connectionstyle="arc3,rad=0.12")
    nx.draw_networkx_edges(g, pos, edgelist=down, edge_color="#8a8a8a", width=0.8, **common)
    nx.draw_networkx_edges(g, pos, edgelist=up, edge_color="#d62728", width=2.2, **common)
    for rank in rows:
        ax.text(min(x for x, _ in pos.values()) - 1.8, rank, f"layer {rank}", va="center", fontsize=8,
                color="#555")
    ax.set_title(f"{title}: {len(up)} upward package edges (red) of {len(edges)}")
    ax.axis("off")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="PNG to write")
    p.add_argument("--src", type=Path, default=ROOT / "src", help="folder that holds fite/ (default ./src)")
    p.add_argument("--title", default="fite imports", help="picture title")
    args = p.parse_args()
    edges, layer, bad = package_edges(args.src)
    draw(edges, layer, args.title, args.out)
    up = sorted(e for e, b in edges.items() if b)
    print(f"{len(up)} upward package edges: " + ", ".join(f"{a} -> {b}" for a, b in up))
    print(f"{len(bad)} upward imports:")
    for line in bad:
        print("  " + line)


if __name__ == "__main__":
    main()
