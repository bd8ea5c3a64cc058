"""The autoencoder, its training loop, checkpoints, and torch vs onnxruntime parity."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import tempfile
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from geonav.codes.autoencoder import Autoencoder, loss_terms  # noqa: E402
from geonav.codes.config import PRESETS, AutoencoderConfig  # noqa: E402
from geonav.codes.encoder import OnnxEncoder, preprocess  # noqa: E402
from geonav.codes.export import encode_torch, export_onnx  # noqa: E402
from geonav.codes.train import train_autoencoder  # noqa: E402
from geonav.map_calibrate import split_train_val  # noqa: E402
from tests.conftest import textured  # noqa: E402

H, W = 160, 320
TINY = PRESETS["tiny"]


def views_along_strip(stations: int, laterals: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping 160x320 crops of one texture: (views uint8 (N, H, W), station id (N,))."""
    grey = textured(H + 8 * laterals, W + 12 * stations, seed=seed)[..., 0]
    views = [
        grey[4 * j : 4 * j + H, 12 * i : 12 * i + W]
        for i in range(stations)
        for j in range(laterals)
    ]
    return np.ascontiguousarray(np.stack(views)), np.repeat(np.arange(stations), laterals)


@pytest.fixture(scope="module")
def views() -> np.ndarray:
    return views_along_strip(12, 4)[0]


def _loss_train_mode(model: Autoencoder, x: torch.Tensor) -> float:
    m = copy.deepcopy(model).train()  # batch statistics, like training; no side effects
    with torch.no_grad():
        return float(m.loss(x)[0])


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_encoder_and_decoder_features_pair_up(name: str) -> None:
    cfg = PRESETS[name]
    with torch.device("meta"):  # shapes only: the paper's net is never allocated
        model = Autoencoder(cfg)
        recon, enc, dec = model(torch.empty(2, 1, *cfg.input_hw))
        code = model.encoder(torch.empty(2, 1, *cfg.input_hw))
    assert recon.shape == (2, 1, *cfg.input_hw)
    assert code.shape == (2, cfg.code_dim)
    assert len(enc) == len(dec) == len(cfg.channels) == 5
    h, w = cfg.input_hw
    for k, (e, d) in enumerate(zip(enc, dec, strict=True)):
        assert e.shape == d.shape == (2, cfg.channels[k], h >> (k + 1), w >> (k + 1))


def test_paper_preset_is_as_published() -> None:
    cfg = PRESETS["paper"]
    assert cfg.input_hw == (160, 320) and cfg.code_dim == 1000
    assert cfg.channels[-1] == 1024  # the decoder's linear layer maps the code to 1024 channels
    assert all(b == 2 * a for a, b in zip(cfg.channels, cfg.channels[1:], strict=False))
    assert (cfg.lr, cfg.epochs, cfg.batch_size, cfg.skip_weight) == (1e-4, 20, 32, 0.01)


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="input_hw"):
        AutoencoderConfig(input_hw=(100, 320))
    with pytest.raises(ValueError, match="activation"):
        AutoencoderConfig(activation="tanh")


def test_skip_weight_is_applied(views: np.ndarray) -> None:
    torch.manual_seed(0)
    model = Autoencoder(TINY)
    x = torch.from_numpy(preprocess(views[:4]))
    with torch.no_grad():
        out = model(x)
        total, photo, skip = loss_terms(x, *out, skip_weight=0.01)
        total0, photo0, _ = loss_terms(x, *out, skip_weight=0.0)
        mtotal = model.loss(x)[0]
    assert float(skip) > 0
    assert float(total) == pytest.approx(float(photo) + 0.01 * float(skip), rel=1e-6)
    assert float(total0) == float(photo0) and float(total0) != float(total)
    assert float(mtotal) == pytest.approx(float(total), rel=1e-6)


@pytest.mark.parametrize("activation", ["relu", "leaky_relu"])
def test_a_few_steps_lower_the_training_loss(
    views: np.ndarray, tmp_path: Path, activation: str
) -> None:
    cfg = replace(TINY, epochs=100, activation=activation)
    x = torch.from_numpy(preprocess(views[::3]))
    torch.manual_seed(cfg.seed)
    initial = _loss_train_mode(Autoencoder(cfg), x)
    result = train_autoencoder(views[:40], views[40:], cfg, tmp_path, max_steps=30)
    assert result.history[-1]["steps"] == 30
    final = _loss_train_mode(result.model, x)
    assert final < 0.7 * initial, (initial, final)
    assert result.history[-1]["train_loss"] < 0.7 * result.history[0]["train_loss"]
    assert np.isfinite(result.best_val_loss) and not result.model.training


def _randomise_batchnorm(model: Autoencoder, seed: int) -> None:
    """Non-trivial running statistics and affine terms, as after training."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(0.2 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(n, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(n, generator=g))


@pytest.mark.parametrize("name", ["tiny", "cpu"])
def test_onnx_encoder_matches_torch(views: np.ndarray, tmp_path: Path, name: str) -> None:
    torch.manual_seed(1)
    model = Autoencoder(PRESETS[name])
    _randomise_batchnorm(model, 2)
    path = export_onnx(model, tmp_path / "encoder.onnx")
    assert model.training  # left as it was
    onnx_enc = OnnxEncoder(path, threads=1, batch=4)  # 7 views: batches of 4 and 3
    assert onnx_enc.input_hw == (H, W) and onnx_enc.code_dim == PRESETS[name].code_dim
    images = views[:7]
    diff = np.abs(onnx_enc.encode(images) - encode_torch(model, images))
    assert diff.max() <= 1e-4, diff.max()
    assert not list(tmp_path.glob("*.tmp"))
    # The localizer's two halves give the same codes.
    halves = onnx_enc.encode_normalised(onnx_enc.normalise(images))
    assert np.abs(halves - onnx_enc.encode(images)).max() <= 1e-6


def test_trained_model_exports_and_matches(views: np.ndarray, tmp_path: Path) -> None:
    result = train_autoencoder(views[:24], views[40:], TINY, tmp_path, max_steps=6)
    onnx_enc = OnnxEncoder(export_onnx(result.model, tmp_path / "encoder.onnx"))
    diff = np.abs(onnx_enc.encode(views[40:]) - encode_torch(result.model, views[40:]))
    assert diff.max() <= 1e-4, diff.max()


def test_resume_continues_exactly(views: np.ndarray, tmp_path: Path) -> None:
    cfg = replace(TINY, epochs=2)
    train, val = views[:24], views[40:]
    whole = train_autoencoder(train, val, cfg, tmp_path / "a")
    first = train_autoencoder(train, val, replace(cfg, epochs=1), tmp_path / "b")
    assert first.epochs_run == 1 and (tmp_path / "b" / "checkpoint.pt").is_file()
    assert (tmp_path / "b" / "best.pt").is_file()
    resumed = train_autoencoder(train, val, cfg, tmp_path / "b", resume=True)
    assert resumed.epochs_run == whole.epochs_run == 2 and len(resumed.history) == 2
    for key in ("train_loss", "val_loss", "photometric", "skip", "steps"):
        assert [h[key] for h in resumed.history] == [h[key] for h in whole.history], key
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    for k, v in a["model"].items():
        torch.testing.assert_close(b["model"][k], v, rtol=0, atol=0)
    assert resumed.best_val_loss == whole.best_val_loss
    with pytest.raises(ValueError, match="lr"):
        train_autoencoder(train, val, replace(cfg, lr=1e-2), tmp_path / "b", resume=True)


def test_bad_views_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="uint8"):
        train_autoencoder(
            np.zeros((4, 80, 320), np.uint8), np.zeros((0, H, W), np.uint8), TINY, tmp_path
        )


def test_split_holds_out_whole_stations_deterministically() -> None:
    _, station = views_along_strip(40, 5)
    train, val = split_train_val(station * 0.5, 0.1, seed=3)
    assert not (train & val).any() and (train | val).all()
    held = set(station[val])
    assert len(held) == 4 and held.isdisjoint(station[train])
    again = split_train_val(station * 0.5, 0.1, seed=3)
    assert np.array_equal(again[1], val)
    assert not np.array_equal(split_train_val(station * 0.5, 0.1, seed=4)[1], val)
    _, blocked = split_train_val(station, 0.25, seed=0, block_stations=5)
    runs = np.unique(station[blocked])
    assert len(runs) == 10 and set(runs // 5) == {r // 5 for r in runs}
    assert all((runs // 5 == b).sum() == 5 for b in set(runs // 5))
    assert split_train_val(10, 0.2, seed=0)[1].sum() == 2
    assert not split_train_val(10, 0.0)[1].any()


@pytest.mark.slow
def test_ddp_two_processes_on_gloo(tmp_path: Path) -> None:
    script = tmp_path / "ddp.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import os, sys
            from dataclasses import replace
            import torch
            sys.path.insert(0, {str(Path(__file__).resolve().parents[3])!r})
            from tests.geonav.codes.test_autoencoder import views_along_strip
            from geonav.codes.config import PRESETS
            from geonav.codes.train import train_autoencoder
            torch.set_num_threads(1)
            views, _ = views_along_strip(6, 3)
            r = train_autoencoder(views[:14], views[14:], replace(PRESETS["tiny"], epochs=2),
                                  {str(tmp_path / "work")!r}, device="cpu")
            assert r.epochs_run == 2, r
            print("rank", os.environ["RANK"], "val", r.best_val_loss, flush=True)
            """
        )
    )
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", str(script)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    vals = {line.split()[-1] for line in out.stdout.splitlines() if line.startswith("rank")}
    assert len(vals) == 1  # the validation loss is averaged over ranks
    assert (tmp_path / "work" / "checkpoint.pt").is_file()


def test_whitened_export_matches_torch_and_whitens() -> None:
    from geonav.codes.encoder import fit_whitening
    from geonav.codes.export import encode_torch, export_onnx

    torch.manual_seed(0)
    model = Autoencoder(PRESETS["tiny"]).eval()
    rng = np.random.default_rng(0)
    views = rng.integers(0, 256, (40, 160, 320), dtype=np.uint8)
    raw = encode_torch(model, views, normalise=False)
    mean, proj = fit_whitening(raw)
    white = (raw - mean) @ proj
    # White on the data it was fitted on: zero mean, identity covariance (up to eps).
    assert np.abs(white.mean(axis=0)).max() < 1e-3
    cov = np.cov(white.T)
    k = np.linalg.matrix_rank(raw - raw.mean(0))
    assert np.allclose(np.diag(cov)[:k], 1.0, atol=0.05)
    with tempfile.TemporaryDirectory() as d:
        onnx = export_onnx(model, Path(d) / "w.onnx", whitening=(mean, proj))
        got = OnnxEncoder(onnx).encode(views)
    want = encode_torch(model, views, whitening=(mean, proj))
    assert np.abs(got - want).max() <= 1e-4


def test_a_score_picks_the_epoch(views: np.ndarray, tmp_path: Path) -> None:
    # The score, not the loss, chooses: the second of three epochs scores best.
    scores = iter([0.2, 0.9, 0.5])
    snapshots: list[dict[str, torch.Tensor]] = []

    def score(model: Autoencoder) -> float:
        assert not model.training
        snapshots.append({k: v.clone() for k, v in model.state_dict().items()})
        return next(scores)

    cfg = replace(TINY, epochs=3)
    result = train_autoencoder(views[:24], views[40:], cfg, tmp_path, score_fn=score)
    assert [h["score"] for h in result.history] == [0.2, 0.9, 0.5]
    assert result.best_epoch == 2 and result.best_score == 0.9
    assert result.best_val_loss == result.history[1]["val_loss"]
    for k, v in result.model.state_dict().items():
        torch.testing.assert_close(v, snapshots[1][k], rtol=0, atol=0)
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert best["epoch"] == 2 and best["score"] == 0.9


def test_patience_stops_when_the_score_stops_improving(views: np.ndarray, tmp_path: Path) -> None:
    scores = iter([0.5, 0.7, 0.6, 0.65, 0.9, 0.95])
    cfg = replace(TINY, epochs=6, patience=2)
    result = train_autoencoder(
        views[:16], views[40:], cfg, tmp_path, score_fn=lambda m: next(scores)
    )
    # Best at epoch 2; epochs 3 and 4 do not beat it: stop there, never seeing 0.9.
    assert result.epochs_run == 4 and result.best_epoch == 2 and result.best_score == 0.7
    # A perfect score cannot be beaten: the run stops at once.
    perfect = iter([0.5, 1.0, 0.7, 0.8])
    r = train_autoencoder(
        views[:16], views[40:], cfg, tmp_path / "perfect", score_fn=lambda m: next(perfect)
    )
    assert r.epochs_run == 2 and r.best_epoch == 2 and r.best_score == 1.0
    # Without a score, patience has nothing to watch: every epoch runs.
    plain = train_autoencoder(views[:16], views[40:], replace(cfg, epochs=3), tmp_path / "p")
    assert plain.epochs_run == 3


def test_scores_between_epochs_can_pick_mid_epoch_weights(
    views: np.ndarray, tmp_path: Path
) -> None:
    # 16 views, batch 8: 2 steps per epoch; scored every step. The best is step 3 (epoch 2,
    # mid-epoch), and two worse evaluations after it stop the run.
    scores = iter([0.0, 0.1, 0.2, 0.8, 0.3, 0.4, 0.9])
    snapshots: list[dict[str, torch.Tensor]] = []

    def score(model: Autoencoder) -> float:
        snapshots.append({k: v.clone() for k, v in model.state_dict().items()})
        return next(scores)

    cfg = replace(TINY, epochs=5, patience=2, score_every=1)
    r = train_autoencoder(views[:16], views[40:], cfg, tmp_path, score_fn=score)
    assert [e["step"] for e in r.scores] == [0, 1, 2, 3, 4, 5]  # the initialisation first
    assert r.best_step == 3 and r.best_epoch == 2 and r.best_score == 0.8
    assert r.epochs_run == 3  # stopped in epoch 3, after step 5
    for k, v in r.model.state_dict().items():
        torch.testing.assert_close(v, snapshots[3][k], rtol=0, atol=0)


def test_lcn_encoder_exports_its_normalisation(views: np.ndarray, tmp_path: Path) -> None:
    cfg = replace(TINY, input_norm="lcn")
    torch.manual_seed(2)
    model = Autoencoder(cfg).eval()
    enc = OnnxEncoder(export_onnx(model, tmp_path / "e.onnx"))
    assert enc.input_norm == "lcn"
    diff = np.abs(enc.encode(views[:5]) - encode_torch(model, views[:5]))
    assert diff.max() <= 1e-4
    # LCN ignores a smooth brightness ramp (vignetting, exposure): the codes barely move.
    ramp = np.linspace(0.6, 1.0, W, dtype=np.float32)[None, None, :]
    dimmed = np.clip(views[:5] * ramp, 0, 255).astype(np.uint8)
    cos = np.sum(enc.encode(views[:5]) * enc.encode(dimmed), axis=1)
    unit = OnnxEncoder(export_onnx(Autoencoder(TINY).eval(), tmp_path / "u.onnx"))
    cos_unit = np.sum(unit.encode(views[:5]) * unit.encode(dimmed), axis=1)
    assert unit.input_norm == "unit" and cos.min() > cos_unit.min()


def test_grad_encoder_exports_its_normalisation_and_trains_on_jittered_views(
    views: np.ndarray, tmp_path: Path
) -> None:
    cfg = replace(TINY, input_norm="grad")
    torch.manual_seed(2)
    model = Autoencoder(cfg).eval()
    enc = OnnxEncoder(export_onnx(model, tmp_path / "g.onnx"))
    assert enc.input_norm == "grad"
    assert np.abs(enc.encode(views[:5]) - encode_torch(model, views[:5])).max() <= 1e-4
    # The cross-date preset: edges in, denoising with relighting and geometric jitter.
    dates = PRESETS["cpu-dates"]
    assert dates.input_norm == "grad" and dates.augment
    assert dates.augment_tilt_deg > 0 and dates.augment_scale > 0
    jit = replace(cfg, augment=True, augment_tilt_deg=0.3, augment_scale=0.03, epochs=1)
    r = train_autoencoder(views[:16], views[40:], jit, tmp_path / "t", max_steps=2)
    assert r.epochs_run == 1 and np.isfinite(r.best_val_loss)
    with pytest.raises(ValueError, match="augment_tilt_deg"):
        replace(cfg, augment_tilt_deg=-1.0)
