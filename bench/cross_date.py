"""Across dates, the ablation: what preprocessing, augmentation and code size each buy.

Each variant is one `geonav eval --pairs` (`replay.runs.cross_date.evaluate_pairs`) over the
LEVIR-CD pairs of the shared data (map from image A, flight from image B co-registered onto
A, from B as it ships, and the same date beside it); printed is one JSON object with, per
variant, the pooled and per-place success and RMSE of the accepted fixes and the NEES under
the cross-date calibration.
Slow (the autoencoder variants train four models each, about 5 minutes apiece on 2
cores): run `.venv/bin/python bench/cross_date.py [--variants pca-unit,pca-grad,...]
[--pairs DIR] [--keep DIR]`.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from replay.runs.cross_date import evaluate_pairs

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "levir_cd"

VARIANTS: dict[str, dict[str, Any]] = {
    # The PCA baseline of BASELINES.md, then the same on other inputs and code sizes.
    "pca-unit": {"encoders": ("pca",), "input_norm": "unit"},
    "pca-lcn": {"encoders": ("pca",), "input_norm": "lcn"},
    "pca-grad": {"encoders": ("pca",), "input_norm": "grad"},
    "pca-grad-64": {"encoders": ("pca",), "input_norm": "grad", "code_dim": 64},
    # The autoencoder: the same-date preset (LCN, no augmentation), the same on edges, and
    # the cross-date preset (edges, denoising with relighting and geometric jitter).
    "ae-cpu": {"encoders": ("ae",), "preset": "cpu"},
    "ae-cpu-grad": {"encoders": ("ae",), "preset": "cpu", "input_norm": "grad"},
    "ae-cpu-dates": {"encoders": ("ae",), "preset": "cpu-dates"},
    # On these small maps the held-out retrieval is perfect at the initialisation, so the
    # selection keeps the untrained network: the same two, trained for one epoch (the
    # augmented one takes about 3 minutes per place) and kept.
    "ae-cpu-grad-loss": {
        "encoders": ("ae",),
        "preset": "cpu",
        "input_norm": "grad",
        "select": "loss",
        "epochs": 1,
    },
    "ae-cpu-dates-loss": {
        "encoders": ("ae",),
        "preset": "cpu-dates",
        "select": "loss",
        "epochs": 1,
    },
}


def _row(result: dict[str, Any]) -> dict[str, Any]:
    enc = result["encoders"][0]
    o = result["overall"][enc]

    def r(v: float) -> float | None:
        return None if not math.isfinite(v) else round(v, 3)

    return (
        {
            key: {k: r(v) if isinstance(v, float) else v for k, v in o[key].items()}
            for key in ("cross_date", "cross_date_as_shipped", "same_date")
        }
        | {
            key: {k: r(v) if isinstance(v, float) else v for k, v in o[key].items()}
            for key in ("nav_cross_date", "nav_same_date")
            if key in o
        }
        | {
            "places": {
                name: {
                    "coregistration_px": [round(v, 2) for v in p["coregistration_px"]],
                    "success_rate": r(p[enc]["cross_date"]["success_rate"]),
                    "rmse_m": r(p[enc]["cross_date"]["rmse_m"]),
                    "nees_cross_date_calibration": r(
                        p[enc]["cross_date"]["nees_cross_date_calibration"]
                    ),
                    "as_shipped_rmse_m": r(p[enc]["cross_date_as_shipped"]["rmse_m"]),
                    "nav_rmse_m": r(p[enc].get("nav_cross_date", {}).get("rmse_m", math.nan)),
                    "nav_nees": r(p[enc].get("nav_cross_date", {}).get("nees_mean", math.nan)),
                    "same_date_rmse_m": r(p[enc]["same_date"]["rmse_m"]),
                }
                for name, p in result["places"].items()
            },
            "total_s": result["total_s"],
        }
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names")
    ap.add_argument("--pairs", type=Path, default=DATA, help="folder with A/ and B/")
    ap.add_argument("--keep", type=Path, default=None, help="keep the runs in this folder")
    args = ap.parse_args()
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        print(f"unknown variants {unknown}; expected some of {list(VARIANTS)}", file=sys.stderr)
        return 2
    if not args.pairs.is_dir():
        print(f"{args.pairs}: no image pairs (expected A/ and B/)", file=sys.stderr)
        return 2
    work = args.keep or Path(tempfile.mkdtemp())
    out: dict[str, Any] = {"bench": "cross_date", "pairs": str(args.pairs), "variants": {}}
    try:
        for name in names:
            res = evaluate_pairs(args.pairs, work / name, **VARIANTS[name])
            out["variants"][name] = _row(res)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
