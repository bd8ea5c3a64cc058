"""A ``pairs`` study: `geonav eval --pairs` evaluations as the runs of a study, on Ray."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from geonav.config import ConfigError
from replay.runs.cross_date import evaluate_pairs
from replay.study.runner import run_study
from replay.study.spec import read_study
from replay.study.tasks import summary_row
from tests.replay.runs.test_cross_date import _pair

STUDY = """
[study]
name = "dates"
kind = "pairs"

[pairs]
root = "pairs"
encoders = ["pca"]
calibration_views = 0
navigate = false
input_norm = "grad"

[variants.small]
pairs = { code_dim = 32 }

[grid.pairs]
seed = [1, 2]
"""


def _untimed(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "total_s"}


def test_a_pairs_study_runs_each_evaluation_as_a_task(tmp_path: Path) -> None:
    _pair(tmp_path / "pairs", "north", 1)
    _pair(tmp_path / "pairs", "south", 2, shift_px=(4, -2))
    (study := tmp_path / "dates.toml").write_text(STUDY)
    spec = read_study(study)
    assert spec.kind == "pairs" and len(spec.runs) == 2
    assert spec.axes == ("variant", "pairs.seed")
    assert spec.runs[1].pairs == {
        "root": str((tmp_path / "pairs").resolve()), "encoders": ["pca"],
        "calibration_views": 0, "navigate": False, "input_norm": "grad", "code_dim": 32,
        "seed": 2,
    }  # fmt: skip
    summary = run_study(spec, tmp_path / "out", workers=2)
    assert summary["runs_ok"] == 2 and summary["executor"] == "ray"
    # each run's row is the evaluation's own, as `geonav eval --pairs` gives it here
    direct = evaluate_pairs(tmp_path / "pairs", tmp_path / "direct", encoders=("pca",),
                            calibration_views=0, navigate=False, input_norm="grad",
                            code_dim=32, seed=2)  # fmt: skip
    row = summary["by_run"]["variant=small seed=2"]
    assert _untimed(row) == _untimed(summary_row(direct))
    assert row["cross_date"]["frames"] > 100 and row["places"].keys() == {"north", "south"}
    lines = (tmp_path / "out" / "results.csv").read_text().splitlines()
    assert len(lines) == 3 and "cross_date_rmse_m" in lines[0]
    assert "| success across dates |" in (tmp_path / "out" / "report.md").read_text()
    # the flights' images are gone, the evaluation's results kept
    runs = list((tmp_path / "out" / "runs").iterdir())
    assert all((r / "pairs" / "cross_date.json").is_file() for r in runs)
    assert not list((tmp_path / "out" / "runs").glob("*/pairs/*/flight_*/mav0/cam0"))
    # resumed: nothing is redone
    again = run_study(spec, tmp_path / "out", resume=True, sequential=True)
    assert json.dumps(again["by_run"], sort_keys=True) == json.dumps(
        summary["by_run"], sort_keys=True
    )


@pytest.mark.parametrize(
    ("text", "key", "words"),
    [
        (STUDY.replace("navigate = false", "navigat = false"), "pairs.navigat", "unknown key"),
        (STUDY.replace('root = "pairs"\n', ""), "pairs.root", "the pairs' folder"),
        (STUDY + "\n[world]\nseed = 1\n", "world", "has no [world]"),
        (STUDY.replace("[grid.pairs]", "[grid.nav]"), "grid.nav.seed", "an axis under pairs"),
        (STUDY.replace('kind = "pairs"', 'kind = "pair"'), "study.kind", "flights or pairs"),
        (STUDY.replace('kind = "pairs"\n', ""), "pairs", 'kind = "pairs"'),
    ],
)
def test_a_bad_pairs_study_is_refused_naming_the_key(
    tmp_path: Path, text: str, key: str, words: str
) -> None:
    (study := tmp_path / "s.toml").write_text(text)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as err:
        read_study(study)
    assert words in str(err.value)
