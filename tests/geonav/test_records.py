"""geonav.records: the fixes table and its CSV."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from geonav.errors import InputError
from geonav.records import FixTable, read_fixes_csv


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "fixes.csv"
    p.write_text(text)
    return p


def test_reads_required_and_optional_columns(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        "t_ns,x_m,y_m,std_x_m,std_y_m,yaw_rad,std_yaw_rad,cov_xy_m2,status\n"
        "100,1.5,-2.0,0.5,0.7,0.3,0.05,0.1,ok\n"
        "200,2.5,-3.0,0.5,0.7,,,0.0,ok\n",
    )
    f = read_fixes_csv(p)
    assert len(f) == 2 and f.t_ns.dtype == np.int64 and list(f.t_ns) == [100, 200]
    assert f.x_m[0] == 1.5 and f.yaw_rad[0] == 0.3 and math.isnan(f.yaw_rad[1])
    assert np.all(np.isnan(f.z_m))  # no z column
    assert np.allclose(f.cov_xy(0), [[0.25, 0.1], [0.1, 0.49]])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t_ns,x_m,y_m,std_x_m\n1,2,3,4\n", "missing std_y_m"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m\n1.5,2,3,4,5\n", ":2: expected an integer t_ns"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m\n1,2,abc,4,5\n", ":2: expected a number for y_m"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m\n1,2,3,4,5\n1,2,3,4,5\n", ":3: t_ns 1 is not after"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m\n1,2,3,0,5\n", "must be > 0"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m,yaw_rad\n1,2,3,4,5,0.1\n", "needs a finite sigma"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m,cov_xy_m2\n1,2,3,1,1,2\n", "smaller than"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m\n1,2,nan,4,5\n", "must be finite"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m\n", "no fixes"),
        ("", "empty"),
        ("t_ns,x_m,y_m,std_x_m,std_y_m\n1,2,3\n", "expected 5 columns"),
    ],
)
def test_bad_files_give_one_line_naming_the_file(tmp_path: Path, text: str, message: str) -> None:
    p = write(tmp_path, text)
    with pytest.raises(InputError, match=message) as info:
        read_fixes_csv(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such fixes file"):
        read_fixes_csv(tmp_path / "nope.csv")


def test_from_xy_and_checks() -> None:
    f = FixTable.from_xy(np.array([1, 2]), [[0, 0], [1, 1]], 0.5, z_m=[3.0, 4.0], std_z_m=0.2)
    assert np.allclose(f.std_y_m, 0.5) and np.allclose(f.std_z_m, 0.2)
    with pytest.raises(ValueError, match="increase"):
        FixTable.from_xy(np.array([2, 1]), [[0, 0], [1, 1]], 0.5)
