"""Exporting a trained autoencoder's encoder to ONNX (`export_onnx`), and its torch twin.

The exported graph takes images (B, 1, H, W) float32 in [0, 1] and gives codes (B, D),
optionally whitened (`WhitenedEncoder`) with the statistics of the map's own training
views; the runtime (`geonav.codes.encoder.OnnxEncoder`) L2-normalises them. `encode_torch`
computes the same codes with torch, for parity checks and for fitting the whitening.
"""

from __future__ import annotations

import copy
import logging
import os
import warnings
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from geonav.codes.autoencoder import Autoencoder
from geonav.codes.encoder import ONNX_NORM_KEY, l2_normalise, preprocess

logger = logging.getLogger(__name__)


class WhitenedEncoder(nn.Module):
    """The encoder followed by a fixed whitening: ``(code - mean) @ proj``.

    Raw autoencoder codes share one dominant direction (reference codes of a map have a
    mean cosine near 0.9999), so their inner products barely discriminate; whitening them
    with the statistics of the map's own training views fixes that (see
    `geonav.codes.encoder.fit_whitening`).
    """

    def __init__(self, encoder: nn.Module, mean: npt.ArrayLike, proj: npt.ArrayLike) -> None:
        super().__init__()
        self.encoder = encoder
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean, np.float32)))
        self.register_buffer("proj", torch.as_tensor(np.asarray(proj, np.float32)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Images (B, 1, H, W) in [0, 1] -> whitened codes (B, D')."""
        return (self.encoder(x) - self.mean) @ self.proj


Whitening = tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]


def _encoder_module(model: Autoencoder, whitening: Whitening | None) -> nn.Module:
    enc = copy.deepcopy(model.encoder).to("cpu").eval()
    return enc if whitening is None else WhitenedEncoder(enc, *whitening).eval()


def export_onnx(
    model: Autoencoder,
    path: Path,
    input_hw: tuple[int, int] | None = None,
    whitening: Whitening | None = None,
) -> Path:
    """Write the encoder as ONNX: input ``images`` (B, 1, H, W) float32, output ``code`` (B, D).

    The code is not L2-normalised (the runtime does that); the batch axis is dynamic;
    BatchNorm uses its running statistics (eval mode). Uses torch's TorchScript-based
    exporter (``dynamo=False``), which needs no onnxscript. The file is written atomically.

    Args:
        model: A trained autoencoder (left unchanged).
        path: Output ``.onnx`` file.
        input_hw: Input height and width [px]; defaults to ``model.config.input_hw``.
        whitening: (mean (D,), proj (D, D')) baked into the graph after the encoder.
    """
    path = Path(path)
    hw = model.config.input_hw if input_hw is None else input_hw
    encoder = _encoder_module(model, whitening)
    dummy = torch.zeros(1, 1, *hw)
    tmp = path.with_name(path.name + ".tmp")
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of the dynamo one (needs onnxscript).
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            encoder,
            (dummy,),
            str(tmp),
            input_names=["images"],
            output_names=["code"],
            dynamic_axes={"images": {0: "batch"}, "code": {0: "batch"}},
            opset_version=17,
            dynamo=False,
            do_constant_folding=True,
        )
    _set_input_norm(tmp, model.config.input_norm)
    os.replace(tmp, path)
    return path


def _set_input_norm(path: Path, norm: str) -> None:
    """Record the input normalisation in the ONNX file's metadata (read by OnnxEncoder)."""
    import onnx

    proto = onnx.load(str(path))
    entry = proto.metadata_props.add()
    entry.key, entry.value = ONNX_NORM_KEY, norm
    onnx.save(proto, str(path))


def encode_torch(
    model: Autoencoder,
    images_u8: npt.ArrayLike,
    batch: int = 64,
    whitening: Whitening | None = None,
    normalise: bool = True,
) -> npt.NDArray[np.float32]:
    """Codes of uint8 views (B, H, W) -> float32 (B, D), in eval mode, on the CPU.

    The torch twin of `geonav.codes.encoder.OnnxEncoder.encode` (L2-normalised unless
    `normalise` is False), for parity checks and for fitting the whitening.
    """
    x = preprocess(images_u8, model.config.input_norm)
    enc = _encoder_module(model, whitening)
    with torch.no_grad():
        out = [enc(torch.from_numpy(x[i : i + batch])).numpy() for i in range(0, len(x), batch)]
    codes = np.concatenate(out) if out else np.zeros((0, model.config.code_dim), np.float32)
    return l2_normalise(codes) if normalise else codes.astype(np.float32)
