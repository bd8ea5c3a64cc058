"""Across dates, the navigator's integrity: with and without a start, and over the wrong map.

`geonav eval --pairs` (`replay.runs.cross_date.evaluate_pairs`) on the shared data's
LEVIR-CD pairs (256 x 256 px at 0.5 m/px, flown at 40 m on the default grid: 0.5 m steps,
+-5 m) and SZTAKI AirChange places (952 x 640 px at 1.5 m/px, flown at 300 m on a 2 m grid,
+-10 m, east along the image), each with the PCA encoder on edges (64 numbers) unless told
otherwise: the localizer alone on each flight over B (windows on the truth), then the
navigator online on it without a start pose, with a start claimed +-10 m (drawn so far off
the truth), over the wrong map (the next place's B flown along this place's path), and on
the flight over A. Printed is one JSON object with, per set, the pooled figures of each
navigation (fused RMSE and mean NEES weighted by the frames with a pose, the NEES's 95%
band, 3-sigma coverage, fixes used beyond 5 sigma, frames searching and lost, places where
the fused RMSE is not above the localizer's, over all frames and over the frames where the
localizer alone has a fix) and the same per place; it is also written to
``OUT/integrity.json`` beside each set's ``report.md`` and ``cross_date.json``.

Run `.venv/bin/python bench/integrity.py [--sets levir,sztaki] [--places N]
[--place-names A,B,...] [--out DIR] [--keep] [--calibration-views 0]`. Slow on 2 cores: one
LEVIR-CD place with `--calibration-views 0` (so without the wrong map, which needs two
places) took 5.3 minutes on 2 busy cores, so `--sets levir --places 2` (the fewest for the
leave-one-out scale and the wrong map) takes about 12 minutes; three SZTAKI places (flights
of 620 frames, 600 m, maps of 6,000 references) took 14 minutes on 2 idle cores, all ten
61 minutes. Without
`--keep` the maps, flights and runs of a set are deleted once it is done and
only its reports kept (on a failure everything is kept).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path
from typing import Any

from geonav.errors import InputError
from replay.runs.cross_date import REPORT, RESULTS, evaluate_pairs, renavigate
from replay.runs.cross_date_nav import NAV_KEYS, NAV_KINDS, SAME_DATE_KEY

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"

SETS: dict[str, dict[str, Any]] = {
    "levir": {"root": SHARED / "levir_cd", "gsd_m": 0.5, "altitude_m": 40.0},
    "sztaki": {
        "root": SHARED / "sztaki",
        "gsd_m": 1.5,
        "altitude_m": 300.0,
        "spacing_m": 2.0,
        "lateral_m": 10.0,
        "cruise_speed_mps": 12.0,
        "max_path_m": 600.0,
    },
}
"""Each set's folder and flight geometry."""


NAV_FIGURES = (
    "frames",
    "frames_with_pose",
    "fixes_used",
    "rmse_m",
    "localizer_rmse_m",
    "fused_le_localizer",
    "rmse_at_fixes_m",
    "localizer_rmse_at_fixes_m",
    "nees_mean",
    "nees_band95",
    "nees_band95_effective",
    "coverage_3sigma",
    "fixes_used_over_5sigma",
    "frames_searching",
    "frames_lost",
    "places_fused_le_localizer",
    "places_fused_le_localizer_at_fixes",
    "places_compared",
)
"""The pooled figures printed of each navigation."""


PLACE_FIGURES = (
    *(k for k in NAV_FIGURES[: NAV_FIGURES.index("frames_searching")] if "band" not in k),
    "fused_le_localizer_at_fixes",
    "status_frames",
    "status_time_s",
)
"""The per-place figures printed of each navigation."""


def _r(v: Any) -> Any:
    if isinstance(v, float):
        return None if not math.isfinite(v) else round(v, 3)
    if isinstance(v, list):
        return [_r(x) for x in v]
    if isinstance(v, dict):
        return {k: _r(x) for k, x in v.items()}
    return v


def _set_row(result: dict[str, Any]) -> dict[str, Any]:
    enc = result["encoders"][0]
    o = result["overall"][enc]
    keys = [k for k in (*NAV_KEYS.values(), SAME_DATE_KEY) if k in o]
    return {
        "altitude_m": result["altitude_m"],
        "grid": result["grid"],
        "localizer": {
            k: _r(o["cross_date"][k])
            for k in ("frames", "accepted", "success_rate", "rmse_m", "nees_cross_date_calibration")
            if k in o["cross_date"]
        },
        "pooled": {k: {f: _r(o[k].get(f)) for f in NAV_FIGURES} for k in keys},
        "places": {
            name: {
                "localizer_rmse_m": _r(p[enc]["cross_date"]["rmse_m"]),
                "cross_date_cov_scale": _r(p[enc]["cross_date"].get("cross_date_cov_scale")),
                **{
                    k: {f: _r(p[enc][k].get(f)) for f in PLACE_FIGURES} for k in keys if k in p[enc]
                },
            }
            for name, p in result["places"].items()
        },
        "total_s": result["total_s"],
    }


def _prune(folder: Path) -> None:
    """Delete a set's maps, flights and runs; keep its results and report."""
    for p in folder.iterdir():
        if p.name in (RESULTS, REPORT):
            continue
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink()


def _names(arg: str | None) -> tuple[str, ...] | None:
    return None if arg is None else tuple(s.strip() for s in arg.split(",") if s.strip())


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--sets", default=",".join(SETS), help="comma-separated: levir, sztaki")
    ap.add_argument("--places", type=int, default=None, help="only the first N places of each")
    ap.add_argument(
        "--place-names", default=None, help="comma-separated: only these places (of one set)"
    )
    ap.add_argument("--out", type=Path, default=Path("bench_out/integrity"), help="output folder")
    ap.add_argument("--keep", action="store_true", help="keep the maps, flights and runs")
    ap.add_argument("--encoder", default="pca", choices=["pca", "ae"], help="the encoder")
    ap.add_argument("--input-norm", default="grad", choices=["unit", "lcn", "grad"])
    ap.add_argument("--code-dim", type=int, default=64, help="code length")
    ap.add_argument(
        "--nav", default=",".join(NAV_KINDS), help=f"navigations, some of {', '.join(NAV_KINDS)}"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the flights and starts")
    ap.add_argument(
        "--calibration-views",
        type=int,
        default=300,
        help="views of each map's same-date calibration (0: none, for a quick run)",
    )
    ap.add_argument(
        "--renavigate",
        action="store_true",
        help="navigate again, with the current navigator, the maps and flights a run with "
        "--keep left in OUT (the localizer-alone figures stay that run's)",
    )
    ap.add_argument("--no-vo", action="store_true", help="navigate without the visual odometry")
    args = ap.parse_args()
    if args.no_vo:
        from geonav.nav.navigator_config import NavigatorConfig
        from replay.runs import cross_date_nav

        cross_date_nav.BASE_NAVIGATOR = NavigatorConfig(vo=False)
    names = [s.strip() for s in args.sets.split(",") if s.strip()]
    unknown = [s for s in names if s not in SETS]
    if unknown:
        print(f"unknown sets {unknown}; expected some of {list(SETS)}", file=sys.stderr)
        return 2
    if args.places is not None and args.places < 1:
        print(f"--places: expected a number >= 1, got {args.places}", file=sys.stderr)
        return 2
    for name in names:
        if not SETS[name]["root"].is_dir():
            print(f"{SETS[name]['root']}: no such folder of image pairs", file=sys.stderr)
            return 2
    kinds = tuple(k.strip().replace("-", "_") for k in args.nav.split(",") if k.strip())
    out: dict[str, Any] = {
        "bench": "integrity",
        "encoder": args.encoder,
        "input_norm": args.input_norm,
        "code_dim": args.code_dim,
        "navigate": list(kinds),
        "sets": {},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    for name in names:
        cfg = dict(SETS[name])
        folder = args.out / name
        try:
            if args.renavigate:
                out["sets"][name] = _set_row(renavigate(folder))
                continue
            res = evaluate_pairs(  # on failure, everything is kept to look at
                cfg.pop("root"),
                folder,
                encoders=(args.encoder,),
                input_norm=args.input_norm,
                code_dim=args.code_dim,
                navigate=kinds,
                seed=args.seed,
                calibration_views=args.calibration_views,
                max_pairs=args.places,
                place_names=_names(args.place_names),
                **cfg,
            )
        except InputError as exc:
            print(exc, file=sys.stderr)
            return 2
        if not args.keep:
            _prune(folder)
        out["sets"][name] = _set_row(res)
    (args.out / "integrity.json").write_text(json.dumps(out, indent=2) + "\n")
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
