"""Across dates, the ablation: what preprocessing, augmentation and code size each buy.

A study (`geonav study`, kind ``pairs``): each variant is one run, one `geonav eval --pairs`
(`replay.runs.cross_date.evaluate_pairs`), as a task on an embedded Ray, over the
LEVIR-CD pairs of the shared data (map from image A, flight from image B co-registered onto
A, from B as it ships, and the same date beside it); printed is one JSON object with, per
variant, the pooled and per-place success and RMSE of the accepted fixes and the NEES under
the cross-date calibration.
Slow (the autoencoder variants train four models each, about 5 minutes apiece on 2
cores, two at once): run `.venv/bin/python bench/cross_date.py [--variants
pca-unit,pca-grad,...] [--pairs DIR] [--keep DIR [--resume [--retry-failed]]]
[--workers N | --sequential]`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from replay.study.runner import run_study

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


def study_toml(root: Path, names: list[str]) -> str:
    """The study of the chosen variants: one `evaluate_pairs` run each."""
    import tomli_w

    variants = {n: {"pairs": {k: list(v) if isinstance(v, tuple) else v
                              for k, v in VARIANTS[n].items()}} for n in names}  # fmt: skip
    doc = {"study": {"name": "cross_date", "kind": "pairs"}, "pairs": {"root": str(root)},
           "variants": variants}  # fmt: skip
    return tomli_w.dumps(doc)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names")
    ap.add_argument("--pairs", type=Path, default=DATA, help="folder with A/ and B/")
    ap.add_argument("--keep", type=Path, default=None, help="the study folder (kept)")
    ap.add_argument("--resume", action="store_true", help="finish the study in --keep")
    ap.add_argument("--retry-failed", action="store_true", help="with --resume, redo failed")
    ap.add_argument("--workers", type=int, default=None, help="tasks at once (default: cores)")
    ap.add_argument("--sequential", action="store_true", help="one after another, no Ray")
    args = ap.parse_args()
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        print(f"unknown variants {unknown}; expected some of {list(VARIANTS)}", file=sys.stderr)
        return 2
    if not args.pairs.is_dir():
        print(f"{args.pairs}: no image pairs (expected A/ and B/)", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp())
    work = args.keep or tmp / "study"
    try:
        study = tmp / "cross_date.toml"
        study.write_text(study_toml(args.pairs.resolve(), names))
        summary = run_study(study, work, resume=args.resume, retry_failed=args.retry_failed,
                            workers=args.workers,
                            sequential=args.sequential, progress=True)  # fmt: skip
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    rows = {k.removeprefix("variant="): v for k, v in summary["by_run"].items()}
    out = {"bench": "cross_date", "pairs": str(args.pairs), "study": str(work),
           "executor": summary["executor"], "workers": summary["workers"],
           "wall_s": round(summary["wall_s"], 1), "runs_failed": summary["runs_failed"],
           "variants": rows}  # fmt: skip
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0 if not summary["runs_failed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
