"""A study file (STUDY.toml) read, checked and expanded into its runs.

A study is a grid of flights, each simulated over a map, navigated online and offline and
evaluated (`replay.study.tasks`). The file's tables:

- ``[study]``: ``name`` (default: the file's stem), ``modes`` (``["online", "offline"]``),
  ``kind`` (``flights``, the default, or ``pairs``: see below);
- ``[world]``: the map every run flies over (`WorldSpec`): a procedural world
  (``size_m``, ``seed``, ``path_m``, the map's grid and encoder), or ``map = "PATH"``, an
  existing map with codes (a real one);
- ``[sim.flight]`` and ``[nav]``: every run's settings, the tables of `geonav sim flight`
  and `geonav nav` (`replay.sim.flight.SimConfig`, `replay.runs.nav_settings.NavSettings`);
- ``[variants.NAME]``: named alternatives, each holding ``sim.flight`` and ``nav`` tables
  merged over the common ones (settings to compare: ``[variants.no_vo.nav.navigator]
  visual_odometry = false``); the variants are one axis of the grid, named ``variant``;
- ``[grid]``: the axes. Every leaf is a list of values for the key at its place:
  ``[grid.sim.flight] seed = [0, 1, 2]``, ``[grid.world] seed = [0, 1]``, ``[grid.nav.faults]
  blackout_start_s = [10.0]``. A setting whose value is a list takes a list of lists;
- ``[zip]``: lists of one length taken together, as one axis (``[zip.sim.flight] seed =
  [100, 101]`` with ``condition = ["noon", "dusk"]``: seed 100 at noon, 101 at dusk).

A study of ``kind = "pairs"`` runs `replay.runs.cross_date.evaluate_pairs` instead (what
``geonav eval --pairs`` does: maps from the older images of real two-date pairs, flights
over the newer), one evaluation per run: its ``[pairs]`` table holds that function's
arguments (``root``, the pairs' folder, relative to the study file; ``encoders``,
``input_norm``, ``preset``, ...), and the variants and axes are ``pairs`` tables and keys
(``[variants.grad.pairs] input_norm = "grad"``, ``[grid.pairs] code_dim = [64, 256]``); it
has no ``[world]``, ``[sim]`` or ``[nav]``.

The runs are every combination of the axes (variants first, then the axes in the order
written, then the zipped ones). Each is checked up front (an unknown key or a bad value
is a one-line error naming the file and the key, before anything runs) and named by a
hash of what it runs, so a run keeps its folder when axes are added or reordered.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from geonav.config import ConfigError, from_dict, read_toml

MODES = ("online", "offline")
TABLES = ("study", "world", "sim", "nav", "pairs", "variants", "grid", "zip")
"""The top-level tables of a study file."""


@dataclass(frozen=True)
class WorldSpec:
    """The map a run flies over: a procedural world built into a map, or an existing map."""

    map: str | None = None
    """An existing map folder with codes (relative to the study file); the other keys must
    then be left out."""
    size_m: tuple[float, float] = (400.0, 300.0)
    """The procedural world's extent, east and north [m]."""
    seed: int = 0
    """The world's layout seed."""
    path_m: float = 120.0
    """The map covers the first this many metres of the world's planned path [m]."""
    flight_epoch: int = 0
    """The world's date the flights see: 0 the map's own, 1 its other date (fields, trees
    and buildings changed)."""
    spacing_m: float = 0.5
    """Reference grid spacing along and across the path [m]."""
    lateral_m: float = 5.0
    """Reference grid half-width across the path [m]."""
    encoder: Literal["ae", "pca"] = "pca"
    """The map's codes (`geonav map train --encoder`)."""
    max_steps: int | None = 25
    """Training steps of the autoencoder (``ae`` only)."""
    calibration_views: int = 200
    """Views for the fix covariance's calibration."""

    def __post_init__(self) -> None:
        if not (len(self.size_m) == 2 and all(v > 0 for v in self.size_m)):
            raise ValueError(f"size_m must be two positive numbers, got {self.size_m!r}")
        if not self.path_m > 0:
            raise ValueError(f"path_m must be > 0, got {self.path_m!r}")
        if self.flight_epoch not in (0, 1):
            raise ValueError(f"flight_epoch must be 0 or 1, got {self.flight_epoch!r}")
        if not (self.spacing_m > 0 and self.lateral_m >= 0):
            raise ValueError("spacing_m must be > 0 and lateral_m >= 0")

    def key(self) -> str:
        """A hash of everything that makes the map (its folder's name)."""
        return _hash(asdict(self))


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: its world, its tables and the grid values that made it."""

    index: int
    """Position in the study's order."""
    values: dict[str, Any]
    """The grid's value per axis (``variant``, ``sim.flight.seed``, ...)."""
    world: WorldSpec
    sim: dict[str, Any]
    """The run's ``[sim.flight]`` table, resolved (common, variant, grid)."""
    nav: dict[str, Any]
    """The run's ``[nav]`` table, resolved."""
    modes: tuple[str, ...]
    pairs: dict[str, Any] | None = None
    """A ``pairs`` study's run: `replay.runs.cross_date.evaluate_pairs`'s arguments (the
    world, sim and nav tables are then unused)."""

    @property
    def run_id(self) -> str:
        """The run's name: a hash of what it runs (not of where it sits in the grid)."""
        if self.pairs is not None:
            return _hash({"pairs": self.pairs})
        return _hash({"world": asdict(self.world), "sim": self.sim, "nav": self.nav,
                      "modes": list(self.modes)})  # fmt: skip


@dataclass(frozen=True)
class Study:
    """A study file, expanded."""

    path: Path
    name: str
    axes: tuple[str, ...]
    """The grid's axes, in the runs' order (``variant`` first when there are variants)."""
    runs: tuple[RunSpec, ...]
    modes: tuple[str, ...] = MODES
    worlds: dict[str, WorldSpec] = field(default_factory=dict)
    """The distinct maps, by `WorldSpec.key` (none in a ``pairs`` study)."""
    kind: Literal["flights", "pairs"] = "flights"
    """What a run is: a flight, or an evaluation of image pairs (`RunSpec.pairs`)."""


def _hash(obj: Any) -> str:
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha1(text.encode()).hexdigest()[:12]  # noqa: S324 (a name, not security)


def _leaves(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out += _leaves(v, key)
        else:
            out.append((key, v))
    return out


def _merge(into: dict[str, Any], data: Mapping[str, Any]) -> None:
    for k, v in data.items():
        if isinstance(v, Mapping) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = copy.deepcopy(v) if isinstance(v, dict | list) else v


def _set(data: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    for part in parents:
        data = data.setdefault(part, {})
    data[last] = value


def _tables(raw: Mapping[str, Any], path: Path, where: str) -> tuple[dict[str, Any], ...]:
    """The (world, sim.flight, nav) tables a table of the file holds."""
    sim = raw.get("sim", {})
    if not isinstance(sim, Mapping) or set(sim) - {"flight"}:
        raise ConfigError(path, f"{where}sim", "expected a [sim.flight] table only")
    out = []
    for key, table in (("world", raw.get("world", {})), ("sim.flight", sim.get("flight", {})),
                       ("nav", raw.get("nav", {}))):  # fmt: skip
        if not isinstance(table, Mapping):
            raise ConfigError(path, f"{where}{key}", "expected a table")
        out.append(dict(copy.deepcopy(table)))
    return tuple(out)


def read_study(path: Path | str) -> Study:
    """Read, check and expand a study file.

    Raises:
        ConfigError: An unknown table or key, a bad value, an empty axis (one line naming
            the file and the key).
    """
    from replay.runs.nav_settings import NavSettings
    from replay.sim.flight import SimConfig

    path = Path(path)
    raw = read_toml(path)
    for top in raw:
        if top not in TABLES:
            expected = ", ".join(f"[{t}]" for t in TABLES)
            raise ConfigError(path, top, f"unknown table; expected one of: {expected}")
    head = raw.get("study", {})
    if not isinstance(head, Mapping) or set(head) - {"name", "modes", "kind"}:
        raise ConfigError(path, "study", "expected the keys name, modes and kind only")
    name = str(head.get("name", path.stem))
    kind = head.get("kind", "flights")
    if kind not in ("flights", "pairs"):
        raise ConfigError(path, "study.kind", f"expected flights or pairs, got {kind!r}")
    if kind == "pairs":
        return _pairs_study(raw, path, name)
    if "pairs" in raw:
        raise ConfigError(path, "pairs", 'a [pairs] table needs [study] kind = "pairs"')
    modes = tuple(head.get("modes", MODES))
    if not modes or any(m not in MODES for m in modes) or len(set(modes)) != len(modes):
        raise ConfigError(path, "study.modes", f"expected some of {list(MODES)}, got {modes!r}")
    world0, sim0, nav0 = _tables(raw, path, "")
    variants = _variants(raw, path, {"sim", "nav"}, "[sim.flight] and [nav] tables")
    groups, axes = _groups(raw, path, variants, ("world", "sim", "nav"))
    runs: list[RunSpec] = []
    worlds: dict[str, WorldSpec] = {}
    for index, combo in enumerate(itertools.product(*groups)):
        world, sim, nav = copy.deepcopy(world0), copy.deepcopy(sim0), copy.deepcopy(nav0)
        values = {k: v for part in combo for k, v in part.items()}
        for key, value in values.items():
            if key == "variant":
                _, vsim, vnav = _tables(variants[value], path, f"variants.{value}.")
                _merge(sim, vsim)
                _merge(nav, vnav)
            elif key.startswith("world."):
                _set(world, key[len("world.") :], value)
            elif key.startswith("sim.flight."):
                _set(sim, key[len("sim.flight.") :], value)
            else:
                _set(nav, key[len("nav.") :], value)
        if "map" in world and world["map"] is not None:
            extra = sorted(set(world) - {"map"})
            if extra:
                raise ConfigError(path, f"world.{extra[0]}", "an existing map takes no world keys")
            world["map"] = str((path.parent / str(world["map"])).resolve())
        spec = from_dict(WorldSpec, world, path, "world")
        from_dict(SimConfig, sim, path, "sim.flight")
        settings = from_dict(NavSettings, nav, path, "nav")
        if settings.start_xy is not None:
            raise ConfigError(path, "nav.start_xy", "not in a study (use start_offset_m)")
        for drop in ("mode", "threads"):  # the study's modes; one thread per run
            nav.pop(drop, None)
        run = RunSpec(index, values, spec, sim, nav, modes)
        runs.append(run)
        worlds.setdefault(spec.key(), spec)
    return Study(path, name, tuple(axes), tuple(runs), modes, worlds)


def _variants(
    raw: Mapping[str, Any], path: Path, allowed: set[str], expected: str
) -> Mapping[str, Any]:
    variants = raw.get("variants", {})
    if not isinstance(variants, Mapping) or not all(
        isinstance(v, Mapping) for v in variants.values()
    ):
        raise ConfigError(path, "variants", "expected [variants.NAME] tables")
    for vname, vtable in variants.items():
        if set(vtable) - allowed:
            raise ConfigError(path, f"variants.{vname}", f"expected {expected}")
    return variants


def _groups(
    raw: Mapping[str, Any], path: Path, variants: Mapping[str, Any], roots: tuple[str, ...]
) -> tuple[list[list[dict[str, Any]]], list[str]]:
    """The axes as groups of settings (one per [grid] list, one for all of [zip]); names."""
    groups: list[list[dict[str, Any]]] = []
    if variants:
        groups.append([{"variant": name} for name in variants])
    for key, axis_values in _axis_leaves(raw, "grid", path, roots):
        groups.append([{key: v} for v in axis_values])
    zipped = _axis_leaves(raw, "zip", path, roots)
    if zipped:
        n = {len(v) for _, v in zipped}
        if len(n) != 1:
            raise ConfigError(path, "zip", "expected lists of one length (taken together)")
        groups.append([{k: v[i] for k, v in zipped} for i in range(n.pop())])
    axes = [k for g in groups for k in g[0]]
    twice = sorted({k for k in axes if axes.count(k) > 1})
    if twice:
        raise ConfigError(path, twice[0], "an axis of both [grid] and [zip]")
    return groups, axes


def _pairs_study(raw: Mapping[str, Any], path: Path, name: str) -> Study:
    """A study whose runs are `evaluate_pairs` calls (see the module)."""
    import inspect

    from replay.runs.cross_date import evaluate_pairs

    for table in ("world", "sim", "nav"):
        if table in raw:
            raise ConfigError(path, table, "a pairs study has no [world], [sim] or [nav]")
    base = raw.get("pairs", {})
    if not isinstance(base, Mapping):
        raise ConfigError(path, "pairs", "expected a table")
    variants = _variants(raw, path, {"pairs"}, "a [pairs] table")
    groups, axes = _groups(raw, path, variants, ("pairs",))
    known = set(inspect.signature(evaluate_pairs).parameters) - {"out", "progress"}
    runs = []
    for index, combo in enumerate(itertools.product(*groups)):
        args = dict(copy.deepcopy(base))
        values = {k: v for part in combo for k, v in part.items()}
        for key, value in values.items():
            if key == "variant":
                vtable = variants[value].get("pairs", {})
                if not isinstance(vtable, Mapping):
                    raise ConfigError(path, f"variants.{value}.pairs", "expected a table")
                _merge(args, vtable)
            else:
                _set(args, key[len("pairs.") :], value)
        for key, value in args.items():
            where = f"pairs.{key}"
            if key not in known:
                raise ConfigError(path, where, f"unknown key; expected some of {sorted(known)}")
            if isinstance(value, Mapping):
                raise ConfigError(path, where, "expected a value, not a table")
        if "root" not in args:
            raise ConfigError(path, "pairs.root", "expected the pairs' folder")
        args["root"] = str((path.parent / str(args["root"])).resolve())
        runs.append(RunSpec(index, values, WorldSpec(), {}, {}, (), pairs=args))
    return Study(path, name, tuple(axes), tuple(runs), (), {}, kind="pairs")


def _axis_leaves(
    raw: Mapping[str, Any], table: str, path: Path, roots: tuple[str, ...]
) -> list[tuple[str, list[Any]]]:
    """The (key, values) of the [grid] or [zip] table, checked."""
    grid = raw.get(table, {})
    if not isinstance(grid, Mapping):
        raise ConfigError(path, table, "expected a table")
    out = []
    for key, values in _leaves(grid):
        root = key.split(".")[0]
        if root not in roots:
            under = "pairs" if roots == ("pairs",) else "world, sim.flight or nav"
            raise ConfigError(path, f"{table}.{key}", f"expected an axis under {under}")
        if root == "sim" and not key.startswith("sim.flight."):
            raise ConfigError(path, f"{table}.{key}", "expected an axis under sim.flight")
        if not isinstance(values, list) or not values:
            raise ConfigError(path, f"{table}.{key}", f"expected a list of values, got {values!r}")
        out.append((key, values))
    return out


def describe(run: RunSpec) -> str:
    """The run's grid values in one short line (``seed=1 condition=noon``)."""
    if not run.values:
        return "the only run"
    return " ".join(f"{k.rsplit('.', 1)[-1]}={_short(v)}" for k, v in run.values.items())


def _short(v: Any) -> str:
    return json.dumps(v) if isinstance(v, list | dict) else str(v)
