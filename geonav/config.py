"""Frozen config dataclasses to and from plain dicts and TOML files.

`from_dict` builds a (nested) config dataclass from the dict `tomllib` reads, checking
every key and value against the fields' annotations (int, float, bool, str, Path,
tuples, ``X | None``, Literal, nested dataclasses); `to_dict` goes the other way, and
`dumps_toml` / `write_toml` write it as TOML (with tomli_w).

TOML has no null. `to_dict` leaves a None value out, and `from_dict` gives a key left
out its field's default: so in a config file, an omitted key means the default, and
the settings whose default is None ("none", "the map's calibration", ...) are set by
leaving them out. A None that is not its field's default cannot be written
(`dumps_toml` refuses it rather than write a file that reads back differently).

Bad input raises `ConfigError`, an `InputError` whose one-line message names the file,
the key as a dotted path and what was expected, e.g.
``run/config.toml: nav.navigator.fuse.keyframe_dt_s: expected a number, got 'fast'``.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from geonav.errors import InputError

T = TypeVar("T")


class ConfigError(InputError):
    """A config file (or setting) that does not fit its dataclass.

    Attributes:
        source: The file (or "the command line") the bad setting came from.
        key: The setting as a dotted path (``nav.navigator.fuse.keyframe_dt_s``), or the
            table's path when a check across its fields failed; "" for the whole file.
        expected: What was expected, and what was found.
    """

    def __init__(self, source: str | Path, key: str, expected: str) -> None:
        self.source = str(source)
        self.key = key
        self.expected = expected
        super().__init__(f"{source}: {key}: {expected}" if key else f"{source}: {expected}")


# -- reading -------------------------------------------------------------------------------------


def read_toml(path: Path | str) -> dict[str, Any]:
    """The tables of a TOML file, as `tomllib` reads them.

    Raises:
        ConfigError: No such file, or not TOML (the message gives the line).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(path, "", "no such config file") from None
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read the config file ({exc.strerror})") from None
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(path, "", "expected a UTF-8 TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "", f"expected a TOML file ({exc})") from None


def from_dict(cls: type[T], data: Mapping[str, Any], source: str | Path, key: str = "") -> T:
    """Build the config dataclass `cls` from `data` (a table of a TOML file).

    Args:
        cls: A dataclass whose fields all have defaults (nested dataclasses allowed).
        data: Field values by name; a missing name takes its default.
        source: Where `data` came from, for messages (a file name).
        key: Dotted path of `data` in its file, for messages (``nav.navigator``).

    Returns:
        The dataclass, as its constructor (and `__post_init__` checks) made it.

    Raises:
        ConfigError: An unknown key (the message lists the valid ones), a value of the
            wrong type, or one the dataclass refuses.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(source, key, f"expected a table, got {_shown(data)}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        path = f"{key}.{name}" if key else str(name)
        if name not in fields:
            raise ConfigError(
                source, path, f"unknown key; expected one of: {', '.join(sorted(fields))}"
            )
        kwargs[name] = _value(hints[name], value, source, path)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        message = str(exc)
        # "keyframe_dt_s must be > 0, got -1.0": the dataclass named the field.
        named = next((n for n in fields if message.startswith(f"{n} must ")), None)
        if named is not None:
            path = f"{key}.{named}" if key else named
            raise ConfigError(source, path, message[len(named) + 1 :]) from None
        raise ConfigError(source, key, message) from None


def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except NameError as exc:  # an annotation imported only for type checking
        raise TypeError(f"cannot resolve the field types of {cls.__name__}: {exc}") from None


def _value(tp: Any, value: Any, source: str | Path, key: str) -> Any:
    """`value` checked against (and converted to) the annotation `tp`."""
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        members = typing.get_args(tp)
        if value is None and type(None) in members:
            return None
        for member in members:
            if member is type(None):
                continue
            try:
                return _value(member, value, source, key)
            except ConfigError:
                continue
        raise ConfigError(source, key, f"expected {_describe(tp)}, got {_shown(value)}")
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return from_dict(tp, value, source, key)
    if origin is tuple or origin is list:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(source, key, f"expected {_describe(tp)}, got {_shown(value)}")
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            item = args[0] if args else Any
            items = [_value(item, v, source, f"{key}[{i}]") for i, v in enumerate(value)]
        else:
            if len(value) != len(args):
                raise ConfigError(source, key, f"expected {_describe(tp)}, got {_shown(value)}")
            items = [
                _value(a, v, source, f"{key}[{i}]")
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            ]
        return tuple(items) if origin is tuple else items
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(source, key, f"expected {_describe(tp)}, got {_shown(value)}")
        return value
    if tp is Any:
        return value
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif tp is str:
        ok = isinstance(value, str)
    elif tp is Path:
        ok = isinstance(value, str | Path)
        value = Path(value) if ok else value
    else:
        raise TypeError(f"{key}: config fields of type {tp!r} are not supported")
    if not ok:
        raise ConfigError(source, key, f"expected {_describe(tp)}, got {_shown(value)}")
    return value


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        members = [m for m in typing.get_args(tp) if m is not type(None)]
        return " or ".join(_describe(m) for m in members)
    if dataclasses.is_dataclass(tp):
        return "a table"
    if origin is tuple or origin is list:
        args = typing.get_args(tp)
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            return f"an array of {_plural(args[0]) if args else 'values'}"
        if len(set(args)) == 1:
            return f"an array of {len(args)} {_plural(args[0])}"
        return f"an array of {len(args)}: " + ", ".join(_describe(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return names.get(tp, "a file name" if tp is Path else repr(tp))


def _plural(tp: Any) -> str:
    names = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}
    return names.get(tp, f"values ({_describe(tp)})")


def _shown(value: Any) -> str:
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


# -- writing -------------------------------------------------------------------------------------


def to_dict(obj: Any, keep_none: bool = False) -> dict[str, Any]:
    """A config dataclass as nested dicts of TOML values (tuples become lists).

    Args:
        obj: A dataclass instance.
        keep_none: Keep None values (for merging); by default they are left out, as a
            TOML file must leave them out.
    """
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        raise TypeError(f"expected a dataclass instance, got {type(obj).__name__}")
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        if not f.init:
            continue
        value = _plain(getattr(obj, f.name), keep_none)
        if value is not None or keep_none:
            out[f.name] = value
    return out


def _plain(value: Any, keep_none: bool) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_dict(value, keep_none)
    if isinstance(value, tuple | list):
        return [_plain(v, keep_none) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def dumps_toml(obj: Any, comment: str = "") -> str:
    """TOML text of a config dataclass, or of a dict of them (one table each).

    Args:
        obj: A dataclass instance, or a (nested) dict whose values may be dataclasses.
        comment: Put first, each line as a ``#`` comment.

    Raises:
        ValueError: A None where its field's default is not None (TOML cannot say it).
    """
    import tomli_w

    _check_none(obj, "")
    data = _tables(obj)
    head = "".join(f"# {line}".rstrip() + "\n" for line in comment.splitlines())
    return head + ("\n" if head else "") + tomli_w.dumps(data)


def _tables(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_dict(obj)
    if isinstance(obj, Mapping):
        return {k: _tables(v) for k, v in obj.items()}
    return obj


def _check_none(obj: Any, key: str) -> None:
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            _check_none(v, f"{key}.{k}" if key else str(k))
        return
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        return
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{key}.{f.name}" if key else f.name
        if value is None and f.init:
            default = (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            )
            if default is not None:
                raise ValueError(
                    f"{path} is None but defaults to {default!r}: a TOML file cannot say None"
                )
        _check_none(value, path)


def write_toml(path: Path | str, obj: Any, comment: str = "") -> Path:
    """Write `dumps_toml(obj, comment)` to `path` atomically; returns the path."""
    from geonav.files import atomic_file

    path = Path(path)
    text = dumps_toml(obj, comment)
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
