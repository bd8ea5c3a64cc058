"""geonav.config: dataclass -> TOML -> dataclass, and one-line errors naming file and key."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

from factors.backend import FixedLagConfig
from geonav.config import ConfigError, dumps_toml, from_dict, read_toml, to_dict, write_toml
from geonav.errors import InputError
from geonav.localize.config import LocalizerConfig
from geonav.nav.config import FuseConfig
from geonav.nav.navigator_config import NavigatorConfig


def _round_trip(obj: object) -> object:
    return from_dict(type(obj), tomllib.loads(dumps_toml(obj)), "test.toml")


@pytest.mark.parametrize(
    "cfg",
    [
        NavigatorConfig(),
        NavigatorConfig(
            cov_scale=2.5,
            min_std_yaw_rad=math.radians(0.3),
            fix_decorrelation_per_m=(0.5, 2.0),
            localizer=LocalizerConfig(heading_angles_deg=(-4.0, -2.0, 0.0, 2.0, 4.0)),
            fuse=replace(
                FuseConfig(),
                keyframe_dt_s=0.3,
                fix_loss="cauchy",
                fixed_lag=FixedLagConfig(lag_s=5.0),
            ),
        ),
    ],
)
def test_navigator_config_round_trips_through_toml_unchanged(cfg: NavigatorConfig) -> None:
    assert _round_trip(cfg) == cfg


@pytest.mark.parametrize(
    "cfg",
    [
        LocalizerConfig(),
        LocalizerConfig(window_half_m=3.0, heading=False, top_k=3, heading_estimator="parabola"),
    ],
)
def test_localizer_config_round_trips_through_toml_unchanged(cfg: LocalizerConfig) -> None:
    assert _round_trip(cfg) == cfg


def test_none_values_are_left_out_and_read_back_as_the_default() -> None:
    data = tomllib.loads(dumps_toml(NavigatorConfig()))
    assert "cov_scale" not in data and "fix_decorrelation_per_m" not in data
    assert data["min_std_m"] == NavigatorConfig().min_std_m
    assert from_dict(NavigatorConfig, {}, "empty.toml") == NavigatorConfig()


def test_a_none_over_a_non_none_default_is_refused_when_writing() -> None:
    with pytest.raises(ValueError, match=r"fuse\.fix_loss is None but defaults to 'huber'"):
        dumps_toml(NavigatorConfig(fuse=replace(FuseConfig(), fix_loss=None)))


def test_write_toml_writes_a_comment_and_the_tables(tmp_path: Path) -> None:
    path = write_toml(tmp_path / "c.toml", {"nav": {"navigator": NavigatorConfig()}}, "two\nlines")
    text = path.read_text()
    assert text.startswith("# two\n# lines\n")
    assert (
        from_dict(NavigatorConfig, read_toml(path)["nav"]["navigator"], path) == NavigatorConfig()
    )


def test_unknown_key_names_the_file_the_dotted_key_and_the_valid_keys() -> None:
    with pytest.raises(ConfigError) as info:
        from_dict(
            NavigatorConfig, {"fuse": {"keyframe_dt": 0.3}}, "run/config.toml", "nav.navigator"
        )
    exc = info.value
    assert isinstance(exc, InputError) and exc.key == "nav.navigator.fuse.keyframe_dt"
    message = str(exc)
    assert message.startswith("run/config.toml: nav.navigator.fuse.keyframe_dt: unknown key")
    assert "keyframe_dt_s" in message and "fixed_lag" in message and "\n" not in message


@pytest.mark.parametrize(
    ("data", "key", "says"),
    [
        ({"window_half_m": "wide"}, "window_half_m", "expected a number, got 'wide'"),
        ({"window_half_m": True}, "window_half_m", "expected a number, got true"),
        ({"heading": 1}, "heading", "expected true or false, got 1"),
        ({"top_k": 2.0}, "top_k", "expected an integer, got 2.0"),
        ({"heading_angles_deg": 5.0}, "heading_angles_deg", "expected an array of numbers"),
        ({"heading_angles_deg": [1.0, "x"]}, "heading_angles_deg[1]", "expected a number"),
        ({"window_half_m": -1.0}, "window_half_m", "must be positive"),
    ],
)
def test_bad_value_names_the_key_and_what_was_expected(
    data: dict[str, object], key: str, says: str
) -> None:
    with pytest.raises(ConfigError) as info:
        from_dict(LocalizerConfig, data, "f.toml", "localize.localizer")
    assert info.value.key == f"localize.localizer.{key}"
    assert str(info.value).startswith(f"f.toml: localize.localizer.{key}: ")
    assert says in str(info.value)


def test_integers_are_read_as_floats_and_tuples_from_arrays() -> None:
    cfg = from_dict(LocalizerConfig, {"window_half_m": 3, "heading_angles_deg": [-1, 1]}, "f")
    assert cfg.window_half_m == 3.0 and isinstance(cfg.window_half_m, float)
    assert cfg.heading_angles_deg == (-1.0, 1.0)


@dataclass(frozen=True, slots=True)
class _Inner:
    pair: tuple[int, int] | None = None


@dataclass(frozen=True, slots=True)
class _Outer:
    inner: _Inner = field(default_factory=_Inner)
    name: str = "a"


def test_nested_tables_and_optional_fixed_length_arrays() -> None:
    assert from_dict(_Outer, {"inner": {"pair": [1, 2]}}, "f") == _Outer(_Inner((1, 2)))
    with pytest.raises(ConfigError, match=r"f: inner.pair: expected an array of 2 integers"):
        from_dict(_Outer, {"inner": {"pair": [1, 2, 3]}}, "f")
    with pytest.raises(ConfigError, match=r"f: inner: expected a table, got 3"):
        from_dict(_Outer, {"inner": 3}, "f")
    assert to_dict(_Outer(_Inner((1, 2)))) == {"inner": {"pair": [1, 2]}, "name": "a"}
    assert to_dict(_Outer()) == {"inner": {}, "name": "a"}


def test_read_toml_names_the_file_and_the_line_of_a_syntax_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[nav\nmode = 1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: expected a TOML file .*line 1"):
        read_toml(bad)
    with pytest.raises(ConfigError, match=r"nope\.toml: no such config file"):
        read_toml(tmp_path / "nope.toml")
