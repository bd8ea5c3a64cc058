"""Encoder costs per preset: latency, map-building throughput, storage, training time.

For each autoencoder preset (and PCA): onnxruntime encode latency for batch 1
and 12 (median ms over repeats, 1 and 2 threads), codes per second when
encoding a map (batch 256, 2 threads), bytes per reference image and per metre
of path (42 images per metre) for float16 and int8 codes, and training seconds
per epoch on the first 150 m of turku (6,321 views), measured over a few
hundred steps on this machine and scaled to the epoch. Prints one JSON object.
Run: `.venv/bin/python bench/encoder.py [--presets cpu,paper] [--train-steps 40]`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from geonav.codes.encoder import OnnxEncoder, PcaEncoder

EPOCH_VIEWS = 6321  # first 150 m of turku at 42 views per metre
PER_METRE = 42


def _median_ms(fn: object, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _latency(encode_1: object, encode_12: object) -> dict[str, float]:
    return {
        "batch1_ms": round(_median_ms(encode_1, 30), 3),
        "batch12_ms": round(_median_ms(encode_12, 15), 3),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--train-steps", type=int, default=40, help="steps timed per preset")
    args = ap.parse_args()
    import torch

    from geonav.codes.autoencoder import Autoencoder
    from geonav.codes.config import PRESETS
    from geonav.codes.export import export_onnx

    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    views = rng.integers(0, 256, (256, 160, 320), dtype=np.uint8)
    out: dict[str, object] = {"bench": "encoder", "machine_threads": 2}
    tmp = Path(tempfile.mkdtemp())
    for name in args.presets.split(","):
        cfg = PRESETS[name]
        model = Autoencoder(cfg)
        # Training step time (forward + backward + Adam) at the preset's batch size.
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        x = torch.rand(cfg.batch_size, 1, *cfg.input_hw)
        model.train()
        step_s = []
        for i in range(args.train_steps + 2):
            t0 = time.perf_counter()
            opt.zero_grad()
            total, _, _ = model.loss(x)
            total.backward()
            opt.step()
            if i >= 2:
                step_s.append(time.perf_counter() - t0)
        per_view_s = statistics.median(step_s) / cfg.batch_size
        model.eval()
        onnx = export_onnx(model, tmp / f"{name}.onnx", cfg.input_hw)
        r: dict[str, object] = {
            "code_dim": cfg.code_dim,
            "parameters": int(sum(p.numel() for p in model.parameters())),
            "encoder_onnx_bytes": onnx.stat().st_size,
            "train_ms_per_view": round(per_view_s * 1e3, 3),
            "train_s_per_epoch_turku150": round(per_view_s * EPOCH_VIEWS, 1),
        }
        for threads in (1, 2):
            enc = OnnxEncoder(onnx, threads=threads)
            r[f"encode_{threads}_thread"] = _latency(
                lambda e=enc: e.encode(views[:1]), lambda e=enc: e.encode(views[:12])
            )
        enc = OnnxEncoder(onnx, threads=2, batch=256)
        t0 = time.perf_counter()
        enc.encode(views)
        r["map_codes_per_s"] = round(len(views) / (time.perf_counter() - t0), 1)
        r["bytes_per_image_float16"] = 2 * cfg.code_dim
        r["bytes_per_image_int8"] = cfg.code_dim + 4
        r["bytes_per_metre_float16"] = 2 * cfg.code_dim * PER_METRE
        r["bytes_per_metre_int8"] = (cfg.code_dim + 4) * PER_METRE
        out[name] = r
    pca = PcaEncoder.fit(views, code_dim=256)
    out["pca"] = {
        "code_dim": pca.code_dim,
        "encode_1_thread": _latency(lambda: pca.encode(views[:1]), lambda: pca.encode(views[:12])),
        "bytes_per_image_float16": 2 * pca.code_dim,
        "bytes_per_image_int8": pca.code_dim + 4,
    }
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
