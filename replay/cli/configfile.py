"""``--config FILE``: a command's settings from a TOML table, overridden by its flags.

A config file holds one table per command: ``[nav]`` for `geonav nav`, ``[map.build]``
for `geonav map build`, and so on (`TABLES`); each table's keys are the fields of the
command's settings dataclass (`replay.cli.settings`), nested tables its nested config
dataclasses (``[nav.navigator.fuse]`` is `geonav.nav.config.FuseConfig`). A command reads
its own table and leaves the others' alone, so one file can hold a whole pipeline, and
MAP/config.toml holds how the map was built, trained and calibrated. Unknown tables and
keys are errors.

Precedence, lowest first: the dataclasses' defaults, the file, the flags given. A flag
that the file may also set has a `FromConfig` default, so "not given" is told apart from
"given the default value", and its help still shows the default (``%(default)s``) from
the dataclass. Run folders get the resolved settings as ``config.toml``
(`Section.write`): ``--config RUN/config.toml`` with the same inputs runs it again.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Generic, TypeVar

from geonav.config import ConfigError, from_dict, read_toml, to_dict, write_toml
from geonav.errors import InputError

logger = logging.getLogger(__name__)

S = TypeVar("S")

CONFIG_TOML = "config.toml"
"""The resolved settings a run folder (or map folder) is written with."""

TABLES = ("localize", "map.build", "map.calibrate", "map.train", "nav", "sim.flight")
"""The commands' tables a config file may hold."""

HEADER = """\
The settings geonav ran with, one table per command ([map.build] is `geonav map build`),
every one resolved. Give this file to the same command with --config FILE and the same
inputs to run it again; flags given with it override it. TOML has no null: a setting left
out takes its default (the settings whose default is None are left out: none, the path
tangent, the map's own calibration ...)."""


class FromConfig:
    """The argparse default of a flag that a config file may also set: "not given".

    ``str()`` is the setting's default, for ``%(default)s`` in the help, read from the
    settings dataclass only when the help is shown.
    """

    def __init__(self, section: Section[Any], key: str | None) -> None:
        self.section = section
        self.key = key

    def __str__(self) -> str:
        if self.key is None:
            return "none"
        value = self.section.default(self.key)
        if value is None:
            return "none"
        if isinstance(value, list | tuple):
            return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
        return str(value)

    __repr__ = __str__


class Section(Generic[S]):
    """One command's table of a config file, and the flags that override it.

    Args:
        name: The table, dotted (``map.build``); one of `TABLES`.
        settings: Returns the settings dataclass (imported only when needed: the
            library's config modules are slow to import for ``--help``).
    """

    def __init__(self, name: str, settings: Callable[[], type[S]]) -> None:
        if name not in TABLES:
            raise ValueError(f"unknown config table {name!r}; expected one of {TABLES}")
        self.name = name
        self._settings = settings
        self._flags: dict[str, tuple[str, Callable[[Any], dict[str, Any]]]] = {}

    @property
    def settings_type(self) -> type[S]:
        """The settings dataclass."""
        return self._settings()

    def default(self, key: str) -> Any:
        """The default of a setting (dotted key, relative to the table)."""
        value: Any = to_dict(self.settings_type(), keep_none=True)
        for part in key.split("."):
            value = value[part]
        return value

    def add_config_option(self, group: Any) -> None:
        """Add ``--config FILE``."""
        group.add_argument(
            "--config",
            type=Path,
            default=None,
            metavar="FILE",
            help=f"settings from the [{self.name}] table of this TOML file (e.g. the "
            f"{CONFIG_TOML} an earlier run wrote); flags given override it",
        )

    def option(
        self,
        group: Any,
        *names: str,
        key: str | None = None,
        to: Callable[[Any], dict[str, Any]] | None = None,
        **kwargs: Any,
    ) -> argparse.Action:
        """Add a flag that sets `key` (or the keys `to` returns for its value).

        Args:
            group: The parser or argument group to add it to.
            names: The option strings, as for `add_argument`.
            key: The setting it sets, dotted and relative to the table; `%(default)s`
                in its help shows this setting's default.
            to: For flags that set several settings or convert: the value -> the
                settings it sets ({dotted key: value}).
            kwargs: As for `add_argument`; no ``default`` (the file or dataclass has it).
        """
        if key is None and to is None:
            raise ValueError("give the setting's key, or `to`")
        action: argparse.Action = group.add_argument(
            *names, default=FromConfig(self, key), **kwargs
        )
        option = next((n for n in names if n.startswith("--")), names[0])
        self._flags[action.dest] = (option, to or (lambda v: {key: v}))  # type: ignore[dict-item]
        return action

    def resolve(self, args: argparse.Namespace, defaults: Mapping[str, Any] | None = None) -> S:
        """The settings: dataclass defaults < `defaults` < the --config file < flags given.

        Args:
            args: The parsed command line (``args.config``: the file, or None).
            defaults: The command's own defaults, by dotted key (as when one input
                changes another setting's default).

        Raises:
            ConfigError: A bad file: the message names it and the key.
            InputError: Flags that the settings refuse: the message names them.
        """
        cls = self.settings_type
        data: dict[str, Any] = {}
        for k, v in (defaults or {}).items():
            _set(data, k, v)
        path: Path | None = getattr(args, "config", None)
        source: str = str(path) if path is not None else "defaults"
        if path is not None:
            _merge(data, self.table(read_toml(path), path))
        base = from_dict(cls, data, source, key=self.name)
        given: dict[str, str] = {}
        overrides: dict[str, Any] = {}
        for dest, (option, to) in self._flags.items():
            value = getattr(args, dest, None)
            if isinstance(value, FromConfig):
                continue
            for k, v in to(value).items():
                overrides[k], given[k] = v, option
        if not overrides:
            return base
        merged = to_dict(base, keep_none=True)
        for k, v in overrides.items():
            _set(merged, k, v)
        try:
            return from_dict(cls, merged, "the command line", key=self.name)
        except ConfigError as exc:
            bad = exc.key[len(self.name) + 1 :] if exc.key.startswith(f"{self.name}.") else ""
            named = [o for k, o in given.items() if not bad or k == bad or k.startswith(f"{bad}.")]
            flags = "/".join(dict.fromkeys(named or given.values()))
            raise InputError(f"{flags}: {exc.expected}") from None

    def table(self, tables: Mapping[str, Any], path: Path | str) -> dict[str, Any]:
        """This command's table of a file's `tables`; checks the file's other tables.

        Raises:
            ConfigError: An unknown table, or no table for this command.
        """
        found = check_tables(tables, path)
        table: Any = tables
        for part in self.name.split("."):
            table = table.get(part) if isinstance(table, Mapping) else None
        if table is None:
            have = ", ".join(f"[{t}]" for t in found) or "none"
            raise ConfigError(path, "", f"expected a [{self.name}] table, found {have}")
        return dict(table)

    def write(self, path: Path | str, settings: S, others: Mapping[str, Any] | None = None) -> Path:
        """Write the resolved `settings` as this command's table of the TOML file `path`.

        Args:
            path: The file (``RUN/config.toml``, ``MAP/config.toml``).
            settings: The settings the command ran with.
            others: The other commands' tables to keep (as `read_others` returns them);
                None: those of the file as it is now.
        """
        path = Path(path)
        tables = dict(read_others(path, self.name) if others is None else others)
        _set(tables, self.name, settings)
        write_toml(path, tables, HEADER)
        return path

    def read_others(self, path: Path | str) -> dict[str, Any]:
        """The other commands' tables of `path` (before a command replaces the file)."""
        return read_others(path, self.name)


def check_tables(tables: Mapping[str, Any], path: Path | str) -> list[str]:
    """The commands' tables in a file, checked against `TABLES`.

    Raises:
        ConfigError: A table (or key) that is none of the commands'.
    """
    roots = {t.split(".")[0] for t in TABLES}
    found = []
    for top, value in tables.items():
        subs = sorted(t.split(".", 1)[1] for t in TABLES if t.startswith(f"{top}."))
        if top not in roots or not isinstance(value, Mapping):
            expected = ", ".join(f"[{t}]" for t in TABLES)
            raise ConfigError(path, top, f"unknown table; expected one of: {expected}")
        if not subs:
            found.append(top)
            continue
        for sub in value:
            if sub not in subs or not isinstance(value[sub], Mapping):
                expected = ", ".join(f"[{top}.{s}]" for s in subs)
                raise ConfigError(
                    path, f"{top}.{sub}", f"unknown table; expected one of: {expected}"
                )
            found.append(f"{top}.{sub}")
    return found


def read_others(path: Path | str, name: str) -> dict[str, Any]:
    """The tables of `path` other than `name` ({} when there is no readable file)."""
    path = Path(path)
    if not path.is_file():
        return {}
    try:
        tables = read_toml(path)
        check_tables(tables, path)
    except ConfigError as exc:
        logger.warning("%s; rewriting it with the [%s] table only", exc, name)
        return {}
    root, _, sub = name.partition(".")
    if sub and isinstance(tables.get(root), dict):
        tables[root] = {k: v for k, v in tables[root].items() if k != sub}
        if not tables[root]:
            del tables[root]
    elif not sub:
        tables.pop(root, None)
    return tables


def _set(data: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    for part in parents:
        data = data.setdefault(part, {})
    data[last] = value


def _merge(into: dict[str, Any], data: Mapping[str, Any]) -> None:
    for k, v in data.items():
        if isinstance(v, Mapping) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v
