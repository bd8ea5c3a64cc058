"""Training the autoencoder on rendered reference views (`train_autoencoder`).

`train_autoencoder` takes the views in memory as uint8 (N, H, W) and converts each minibatch
with `geonav.codes.encoder.preprocess`, the same function `OnnxEncoder` applies on board,
so training and inference see identical inputs. It is seeded, checkpoints every epoch and resumes.

Under ``torchrun`` (``WORLD_SIZE`` > 1) it trains with DistributedDataParallel: each process
holds all views, takes every WORLD_SIZE-th view of the common shuffled order, and only rank 0
writes files; `batch_size` is per process.

Exporting the trained encoder to ONNX is `geonav.codes.export`.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import torch.distributed as dist
from torch import nn

from geonav.codes.autoencoder import Autoencoder, loss_terms
from geonav.codes.config import AutoencoderConfig
from geonav.codes.encoder import preprocess
from geonav.imaging.augment import augment_views

logger = logging.getLogger(__name__)

PERFECT_SCORE = 1.0
"""A held-out score (a hit rate) at or above this cannot be beaten: training stops there."""


U8 = npt.NDArray[np.uint8]


CHECKPOINT = "checkpoint.pt"


BEST = "best.pt"


RESUMABLE_FIELDS = ("epochs",)
"""Config fields that may change between a run and its resumption (train for longer)."""


@dataclass
class TrainResult:
    """What `train_autoencoder` returns.

    Attributes:
        model: The weights of the best epoch, in eval mode: the highest `score_fn` when one
            is given, else the lowest validation loss (the training loss when there are no
            validation views).
        history: One entry per epoch: train_loss, photometric and skip (training means),
            val_loss, val_photometric, val_skip, seconds, steps (cumulative optimizer steps),
            and score when `score_fn` is given.
        best_val_loss: The validation loss of the best epoch (NaN when the best score came
            between epoch ends, where no validation loss is computed).
        best_score: The `score_fn` value of the best epoch (NaN without one).
        best_epoch: The epoch (1-based) in which the weights `model` holds were reached.
        best_step: The optimizer step at which they were reached.
        scores: Every `score_fn` evaluation: step and score.
        epochs_run: Epochs completed in total, including those before a resume.
        seconds_per_epoch: Mean wall time of the epochs run in this call [s].
    """

    model: Autoencoder
    history: list[dict[str, float]] = field(default_factory=list)
    best_val_loss: float = math.inf
    best_score: float = math.nan
    best_epoch: int = 0
    best_step: int = 0
    scores: list[dict[str, float]] = field(default_factory=list)
    epochs_run: int = 0
    seconds_per_epoch: float = math.nan


def _config_mismatch(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    keys = sorted((set(a) | set(b)) - set(RESUMABLE_FIELDS))
    return [f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def _save_atomic(obj: dict[str, Any], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _shard(order: npt.NDArray[np.int64], rank: int, world: int) -> npt.NDArray[np.int64]:
    """This rank's views of a shuffled order, padded by wrap-around to equal lengths."""
    if world == 1:
        return order
    pad = (-len(order)) % world
    order = np.concatenate([order, order[:pad]])
    return order[rank::world]


def _all_sum(values: list[float], device: torch.device, world: int) -> list[float]:
    if world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return [float(v) for v in t.cpu()]


def _to_device(x: npt.NDArray[np.float32], device: torch.device) -> torch.Tensor:
    t = torch.from_numpy(x).to(device, non_blocking=True)
    return t.contiguous(memory_format=torch.channels_last)


def _evaluate(
    model: Autoencoder, views: U8, batch: int, device: torch.device, rank: int, world: int
) -> tuple[float, float, float]:
    """Mean (total, photometric, skip) over views in eval mode, averaged over all ranks."""
    model.eval()
    sums = [0.0, 0.0, 0.0, 0.0]
    mine = views[rank::world]
    with torch.no_grad():
        for i in range(0, len(mine), batch):
            x = _to_device(preprocess(mine[i : i + batch], model.config.input_norm), device)
            for j, v in enumerate(model.loss(x)):
                sums[j] += float(v) * len(x)
            sums[3] += len(x)
    total, photometric, skip, n = _all_sum(sums, device, world)
    model.train()
    if n == 0:
        return math.nan, math.nan, math.nan
    return total / n, photometric / n, skip / n


def _check_views(views: U8, hw: tuple[int, int], what: str) -> U8:
    views = np.asarray(views)
    if views.dtype != np.uint8 or views.ndim != 3 or views.shape[1:] != hw:
        raise ValueError(
            f"{what} must be uint8 (N, {hw[0]}, {hw[1]}), got {views.dtype} {views.shape}"
        )
    return views


def train_autoencoder(
    train_views: U8,
    val_views: U8,
    config: AutoencoderConfig,
    workdir: Path,
    resume: bool = False,
    device: str | None = None,
    progress: bool = False,
    max_steps: int | None = None,
    score_fn: Callable[[Autoencoder], float] | None = None,
) -> TrainResult:
    """Train an autoencoder on greyscale views; checkpoints go to `workdir`.

    Args:
        train_views: Training views, uint8 (N, H, W) with (H, W) = ``config.input_hw``.
        val_views: Validation views, uint8 (M, H, W); M may be 0.
        config: Architecture and recipe.
        workdir: Folder for ``checkpoint.pt`` (every epoch) and ``best.pt``; created.
        resume: Continue from ``workdir/checkpoint.pt``; its config must equal `config` except
            for `epochs`, else ValueError.
        device: torch device; None picks ``cuda`` when available, else ``cpu``. Under torchrun
            on CUDA each process uses ``cuda:LOCAL_RANK``.
        progress: Show a tqdm bar per epoch (on rank 0, on a terminal).
        max_steps: Stop after this many optimizer steps in total (tests, smoke runs); the epoch
            it stops in counts as done.
        score_fn: Scores the model (in eval mode) after every epoch and every
            ``config.score_every`` steps, higher is better; the best scored weights are
            kept instead of those of the lowest validation loss, and training stops after
            ``config.patience`` evaluations without a better score: for example the
            retrieval rate on held-out stations (`geonav.map_train`), since a lower
            reconstruction loss need not mean codes that discriminate better. Under DDP
            every rank calls it; it must give the same value on each.

    Returns:
        The best model, the per-epoch history and timings.
    """
    train_views = _check_views(train_views, config.input_hw, "train_views")
    val_views = _check_views(val_views, config.input_hw, "val_views")
    if len(train_views) == 0:
        raise ValueError("train_views is empty")
    workdir = Path(workdir)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    own_group = False
    rank = int(os.environ.get("RANK", "0"))
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if world > 1:
        if dev.type == "cuda":
            dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(dev)
        own_group = not dist.is_initialized()
        if own_group:
            dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    if rank == 0:
        workdir.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(config.seed)
    model = Autoencoder(config).to(dev)
    # channels_last: about 20% faster on CPU (oneDNN), and what cuDNN prefers. Module.to
    # accepts memory_format at run time; torch's overloads omit it.
    model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    rng = np.random.default_rng(config.seed)
    aug_rng = np.random.default_rng([config.seed, rank, 1])  # augmentation: its own stream
    result = TrainResult(model=model)
    best_state: dict[str, torch.Tensor] | None = None
    steps = 0
    if resume:
        ckpt = torch.load(workdir / CHECKPOINT, map_location=dev, weights_only=True)
        diff = _config_mismatch(ckpt["config"], asdict(config))
        if diff:
            raise ValueError(
                f"{workdir / CHECKPOINT}: config differs from the checkpoint's: " + "; ".join(diff)
            )
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        rng.bit_generator.state = ckpt["numpy_rng"]
        if "aug_rng" in ckpt:
            aug_rng.bit_generator.state = ckpt["aug_rng"]
        torch.set_rng_state(ckpt["torch_rng"].cpu())
        result.history = list(ckpt["history"])
        result.epochs_run = int(ckpt["epoch"])
        result.best_val_loss = float(ckpt["best_val_loss"])
        result.best_score = float(ckpt.get("best_score", math.nan))
        result.best_epoch = int(ckpt.get("best_epoch", 0))
        result.best_step = int(ckpt.get("best_step", 0))
        result.scores = list(ckpt.get("scores", []))
        steps = int(ckpt["steps"])
        best_state = torch.load(workdir / BEST, map_location="cpu", weights_only=True)["model"]
        logger.info("resumed from %s after epoch %d", workdir / CHECKPOINT, result.epochs_run)

    net: nn.Module = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None
        )
    model.train()
    from tqdm.auto import tqdm

    epoch_seconds = []
    state = {"since_best": 0, "stop": False}
    if result.scores:
        best_i = int(np.argmax([e["score"] for e in result.scores]))
        state["since_best"] = len(result.scores) - 1 - best_i

    def keep_best(loss: float, score: float) -> None:
        nonlocal best_state
        result.best_val_loss = loss
        result.best_score = score
        result.best_epoch = result.epochs_run + 1  # counted up after the epoch's scoring
        result.best_step = steps
        best_state = {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}
        if rank == 0:
            _save_atomic(
                {
                    "model": best_state,
                    "config": asdict(config),
                    "epoch": result.best_epoch,
                    "step": steps,
                    "val_loss": loss,
                    "score": score,
                },
                workdir / BEST,
            )

    def rate(loss: float) -> float:
        """Score the model now, keep it if best, and count evaluations since the best."""
        assert score_fn is not None  # noqa: S101 (internal invariant)
        model.eval()
        score = float(score_fn(model))
        model.train()
        result.scores.append({"step": float(steps), "score": score})
        if best_state is None or score > result.best_score:
            keep_best(loss, score)
            state["since_best"] = 0
        else:
            state["since_best"] += 1
        if config.patience is not None and state["since_best"] >= config.patience:
            state["stop"] = True
        if result.best_score >= PERFECT_SCORE:  # nothing can beat it (hit rates are <= 1)
            state["stop"] = True
        logger.info("step %d: held-out score %.4f (best %.4f)", steps, score, result.best_score)
        return score

    if score_fn is not None and config.score_every and steps == 0:
        rate(math.nan)  # the initialisation is a candidate too
    while result.epochs_run < config.epochs and (max_steps is None or steps < max_steps):
        if state["stop"]:
            break
        t0 = time.perf_counter()
        order = _shard(rng.permutation(len(train_views)), rank, world)
        starts = range(0, len(order), config.batch_size)
        bar = tqdm(
            starts,
            desc=f"epoch {result.epochs_run + 1}/{config.epochs}",
            unit="batch",
            disable=None if progress and rank == 0 else True,
            leave=False,
        )
        sums = torch.zeros(4, dtype=torch.float64, device=dev)  # summed on device: no syncs
        scored_at = -1
        for i in bar:
            idx = np.sort(order[i : i + config.batch_size])  # sorted: faster gather
            x = _to_device(preprocess(train_views[idx], config.input_norm), dev)
            x_in = x
            if config.augment:
                aug = augment_views(
                    train_views[idx], aug_rng, config.augment_tilt_deg, config.augment_scale
                )
                x_in = _to_device(preprocess(aug, config.input_norm), dev)
            optimizer.zero_grad(set_to_none=True)
            recon, enc, dec = net(x_in)
            terms = loss_terms(x, recon, enc, dec, config.skip_weight)
            terms[0].backward()
            optimizer.step()
            steps += 1
            sums[:3] += torch.stack(terms).detach() * len(x)
            sums[3] += len(x)
            if bar.disable is False and steps % 10 == 0:
                bar.set_postfix(loss=f"{float(terms[0]):.4f}", refresh=False)
            if score_fn is not None and config.score_every and steps % config.score_every == 0:
                rate(math.nan)
                scored_at = steps
                if state["stop"]:
                    break
            if max_steps is not None and steps >= max_steps:
                break
        bar.close()
        tr_total, tr_photo, tr_skip, n = _all_sum(sums.tolist(), dev, world)
        val = _evaluate(model, val_views, config.batch_size, dev, rank, world)
        seconds = time.perf_counter() - t0
        epoch_seconds.append(seconds)
        entry = {
            "epoch": float(result.epochs_run + 1),
            "train_loss": tr_total / n,
            "photometric": tr_photo / n,
            "skip": tr_skip / n,
            "val_loss": val[0],
            "val_photometric": val[1],
            "val_skip": val[2],
            "seconds": seconds,
            "steps": float(steps),
        }
        loss = entry["val_loss"] if len(val_views) else entry["train_loss"]
        if score_fn is not None:
            if scored_at == steps:  # just scored: the epoch's loss belongs to that score
                entry["score"] = result.scores[-1]["score"]
                if result.best_step == steps:
                    result.best_val_loss = loss
            else:
                entry["score"] = rate(loss)
        elif best_state is None or loss < result.best_val_loss:
            keep_best(loss, math.nan)
        result.epochs_run += 1
        result.history.append(entry)
        if rank == 0:
            _save_atomic(
                {
                    "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "epoch": result.epochs_run,
                    "steps": steps,
                    "numpy_rng": rng.bit_generator.state,
                    "aug_rng": aug_rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(),
                    "history": result.history,
                    "scores": result.scores,
                    "config": asdict(config),
                    "best_val_loss": result.best_val_loss,
                    "best_score": result.best_score,
                    "best_epoch": result.best_epoch,
                    "best_step": result.best_step,
                },
                workdir / CHECKPOINT,
            )
        logger.info(
            "epoch %d/%d: train %.5f val %.5f score %.4f (%.0f s)",
            result.epochs_run,
            config.epochs,
            entry["train_loss"],
            entry["val_loss"],
            entry.get("score", math.nan),
            seconds,
        )
        if state["stop"]:
            logger.info(
                "stopping: a perfect score or none better in %d evaluations (best %.4f at step %d)",
                config.patience,
                result.best_score,
                result.best_step,
            )
    if world > 1:
        dist.barrier()
        if own_group:
            dist.destroy_process_group()
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    if epoch_seconds:
        result.seconds_per_epoch = float(np.mean(epoch_seconds))
    return result
