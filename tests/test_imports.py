"""Dependency direction: what each package pulls in, and the import graph of the source.

Two kinds of check. Fresh interpreters import a package or module and look at
`sys.modules` for what it must not pull in (torch on the online path, rerun and replay
below replay). And the source of geonav/, replay/ and factors/ is parsed with `ast`
(every import statement, inside functions too) into a graph between modules and between
sub-packages, which must have no circle, must point replay -> geonav -> factors only, and
must never import a private name from another module (STYLE.md section 1).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from collections import defaultdict
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("replay", "geonav", "factors")
"""The three packages, top of the stack first: each may import only those after it."""
"""Edges of module circles being removed in parallel work, left out of the circle check.

NOTE(coordinator): remove an entry once its circle is gone; the list should end empty."""

HEAVY = ("torch", "cv2", "rerun", "onnxruntime")


def _modules_after(stmt: str) -> set[str]:
    code = f"import sys, json\n{stmt}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return {m.split(".")[0] for m in json.loads(out.stdout.splitlines()[-1])}


def test_factors_imports_neither_torch_cv2_nor_rerun() -> None:
    mods = _modules_after("import factors")
    assert not mods & {"torch", "cv2", "rerun", "onnxruntime", "geonav", "replay"}


@pytest.mark.parametrize(
    "module",
    [
        "geonav",
        "geonav.evaluate",
        "geonav.map_train",
        "geonav.map_calibrate",
        "geonav.geo.frames",
        "geonav.geo.ortho",
        "geonav.geo.path",
        "geonav.geo.waypoints",
        "geonav.imaging.augment",
        "geonav.imaging.camera",
        "geonav.imaging.lighting",
        "geonav.imaging.render",
        "geonav.imaging.sensor",
        "geonav.world.build",
        "geonav.world.canvas",
        "geonav.world.stamps",
        "geonav.world.synth",
        "geonav.world.zones",
        "geonav.refmap.codestore",
        "geonav.refmap.grid",
        "geonav.refmap.retrieval",
        "geonav.refmap.store",
        "geonav.codes.encoder",
        "geonav.localize.calibration",
        "geonav.localize.calibration_store",
        "geonav.localize.calibration_views",
        "geonav.localize.config",
        "geonav.localize.error_model",
        "geonav.localize.fixes",
        "geonav.localize.heading",
        "geonav.localize.kernel",
        "geonav.localize.localizer",
        "geonav.localize.nid",
        "geonav.nav.fuser",
        "geonav.nav.navigator",
    ],
)
def test_online_path_does_not_import_torch_or_rerun(module: str) -> None:
    mods = _modules_after(f"import {module}")
    assert "torch" not in mods and "rerun" not in mods and "replay" not in mods


def test_onnx_encoder_runs_without_torch(tmp_path: object) -> None:
    # Opening a map's encoder and encoding must not pull torch in.
    code = (
        "import numpy as np, sys\n"
        "from geonav.codes.encoder import PcaEncoder, l2_normalise, preprocess\n"
        "x = np.zeros((2, 160, 320), np.uint8)\n"
        "preprocess(x); PcaEncoder.fit(np.random.default_rng(0).integers(0, 255, (8, 160, 320),"
        " dtype=np.uint8), code_dim=4).encode(x)\n"
        "import geonav.codes.encoder as e; e.OnnxEncoder\n"
        "assert 'torch' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_geonav_never_imports_replay_and_cli_loads() -> None:
    mods = _modules_after("import geonav.refmap.store, geonav.imaging.render")
    assert "replay" not in mods
    mods = _modules_after("import replay.cli.main; replay.cli.main.build_parser()")
    assert "torch" not in mods  # --help must not pay for torch
    mods = _modules_after("import replay.runs.nav")  # flying runs without torch
    assert "torch" not in mods


# -- the import graph of the source ------------------------------------------------------------


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _source_modules() -> dict[str, Path]:
    """Every module of the three packages: dotted name -> file."""
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


MODULES = _source_modules()


def _imports(name: str, path: Path) -> list[tuple[str, str | None, int]]:
    """(module imported, name imported from it or None, line) of every project import.

    A ``from a import b`` where ``a.b`` is a module counts as importing that module.
    Relative imports are resolved against the importing module's package.
    """
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out: list[tuple[str, str | None, int]] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in PACKAGES:
                    out.append((alias.name, None, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] not in PACKAGES:
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in MODULES:
                    out.append((sub, None, node.lineno))
                else:
                    out.append((target, alias.name, node.lineno))
    return out


IMPORTS = {name: _imports(name, path) for name, path in MODULES.items()}


def _group(module: str) -> str:
    """The sub-package a module belongs to (``geonav.localize``), or the module itself when
    it sits at a package's top (``geonav.evaluate``, ``factors.imu``) or is a package."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 2 else module


def _graph(edges: Iterable[tuple[str, str]]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = defaultdict(set)
    for a, b in edges:
        if a != b:
            graph[a].add(b)
    return graph


def _circles(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    nodes = set(graph) | {w for ws in graph.values() for w in ws}
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return sorted(found)


def _module_edges() -> list[tuple[str, str]]:
    return [(a, b) for a, imps in IMPORTS.items() for b, _, _ in imps]


def test_the_parse_sees_every_package_and_the_imports_inside_functions() -> None:
    """The graph is built from all the source: a guard against a parse that finds nothing."""
    assert {"geonav.localize.localizer", "replay.cli.main", "factors.imu"} <= set(MODULES)
    # geonav.map_train imports the (torch) trainer inside a function only
    assert "geonav.codes.train" in {b for b, _, _ in IMPORTS["geonav.map_train"]}


def test_no_circle_between_modules() -> None:
    circles = _circles(_graph(_module_edges()))
    assert circles == [], f"modules that import each other in a circle: {circles}"


def test_no_circle_between_sub_packages() -> None:
    edges = [(_group(a), _group(b)) for a, b in _module_edges()]
    circles = _circles(_graph(edges))
    assert circles == [], f"sub-packages that import each other in a circle: {circles}"


def test_packages_import_one_way_replay_geonav_factors() -> None:
    rank = {pkg: i for i, pkg in enumerate(PACKAGES)}
    backwards = [
        f"{a}:{line} imports {b}"
        for a, imps in IMPORTS.items()
        for b, _, line in imps
        if rank[b.split(".")[0]] < rank[a.split(".")[0]]
    ]
    assert backwards == []


def test_no_private_name_is_imported_from_another_module() -> None:
    private = [
        f"{a}:{line} imports {name} from {b}"
        for a, imps in IMPORTS.items()
        for b, name, line in imps
        if b != a
        and (
            (name is not None and name.startswith("_") and not name.startswith("__"))
            or any(part.startswith("_") and part != "__main__" for part in b.split("."))
        )
    ]
    assert private == []
