"""Image encoders behind one interface: the autoencoder through onnxruntime, and PCA.

Neither imports torch: this is what runs on board. Both take greyscale uint8
views (B, H, W) and return L2-normalised float32 codes (B, D), so that the
kernel's inner products are cosine similarities in [-1, 1] whatever the
image's overall brightness, and a code's scale can be stored per vector.

`preprocess` is the one normalisation of images, shared with training
(`geonav.codes.train` calls it too), so that the ONNX encoder sees exactly what the
network saw.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from geonav.errors import InputError

logger = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]


INPUT_NORMS = ("unit", "lcn", "grad")
"""How `preprocess` maps grey values into the network: ``unit`` = v / 255; ``lcn`` = local
contrast normalisation (`local_contrast`); ``grad`` = the locally normalised gradient
magnitude (`gradient_magnitude`), which keeps edges and drops tone and polarity."""
LCN_SIGMA_PX = 8.0
"""Scale of the local mean and standard deviation of `local_contrast` [px]."""
GRAD_SIGMA_PX = 2.0
"""Smoothing before the gradient of `gradient_magnitude` [px]."""
GRAD_NORM_SIGMA_PX = 16.0
"""Scale of the local RMS gradient that `gradient_magnitude` divides by [px]."""
GRAD_FULL_SCALE = 4.0
"""`gradient_magnitude` maps this many local RMS gradients to 1 (and clips above) [-]."""
ONNX_NORM_KEY = "geonav_input_norm"
"""ONNX metadata key naming the input normalisation an exported encoder expects."""


def local_contrast(x: F32, sigma_px: float = LCN_SIGMA_PX, eps: float = 0.02) -> F32:
    """Local contrast normalisation of one image in [0, 1]: 0.5 + 0.2 (x - mu) / (sd + eps).

    mu and sd are the Gaussian-weighted local mean and standard deviation at `sigma_px`;
    the result is clipped to [0, 1]. It removes what varies slowly across the image
    (exposure, vignetting, soft shading) and keeps edges and texture.
    """
    mu = cv2.GaussianBlur(x, (0, 0), sigma_px)
    d = x - mu
    sd = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma_px))
    return np.clip(0.5 + 0.2 * d / (sd + eps), 0.0, 1.0).astype(np.float32)


def gradient_magnitude(
    x: F32,
    sigma_px: float = GRAD_SIGMA_PX,
    norm_sigma_px: float = GRAD_NORM_SIGMA_PX,
    eps: float = 1.0 / 255.0,
) -> F32:
    """Gradient magnitude over its local RMS, of one image in [0, 1], as [0, 1].

    The image is smoothed at `sigma_px`, its Sobel gradient magnitude m is divided by the
    Gaussian-weighted (`norm_sigma_px`) RMS of m plus `eps`, and GRAD_FULL_SCALE of that
    maps to 1. What survives years between two images of a place is mostly where the
    edges are (roads, kerbs, roof outlines, field borders), not their tone, contrast or
    polarity (`geonav eval --pairs` measures it against raw pixels).
    """
    g = cv2.GaussianBlur(x, (0, 0), sigma_px)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1)
    m2 = gx * gx + gy * gy
    rms = np.sqrt(cv2.GaussianBlur(m2, (0, 0), norm_sigma_px))
    m = np.sqrt(m2) / (rms + np.float32(eps))
    return np.clip(m * np.float32(1.0 / GRAD_FULL_SCALE), 0.0, 1.0).astype(np.float32)


def preprocess(images_u8: npt.ArrayLike, norm: str = "unit") -> F32:
    """Images as the network sees them, the same in training, map building and flight.

    Args:
        images_u8: Greyscale views.
        norm: One of `INPUT_NORMS`.

    Shape:
        images_u8: (B, H, W) or (H, W) uint8. Output: (B, 1, H, W) float32 in [0, 1].
    """
    if norm not in INPUT_NORMS:
        raise ValueError(f"norm must be one of {INPUT_NORMS}, got {norm!r}")
    x = np.asarray(images_u8)
    if x.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {x.dtype}")
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3:
        raise ValueError(f"images must be (B, H, W), got shape {x.shape}")
    unit = x.astype(np.float32) * np.float32(1.0 / 255.0)
    if norm != "unit" and len(unit):
        f = local_contrast if norm == "lcn" else gradient_magnitude
        unit = np.stack([f(im) for im in unit])
    return unit[:, None]


def l2_normalise(codes: npt.ArrayLike) -> F32:
    """Rows scaled to unit L2 norm (a zero row stays zero), float32 (B, D)."""
    c = np.asarray(codes, dtype=np.float32)
    n = np.linalg.norm(c, axis=1, keepdims=True)
    return np.divide(c, n, out=np.zeros_like(c), where=n > 0)


def fit_whitening(codes: npt.ArrayLike, eps_rel: float = 1e-3) -> tuple[F32, F32]:
    """PCA whitening of raw codes: (mean (D,), proj (D, D)) with (c - mean) @ proj white.

    Each principal direction is divided by its singular value plus `eps_rel` times the
    largest, so that near-empty directions are not blown up into noise.

    Shape:
        codes: (N, D), N >= 2.
    """
    c = np.asarray(codes, dtype=np.float64)
    if c.ndim != 2 or len(c) < 2:
        raise ValueError(f"codes must be (N >= 2, D), got {c.shape}")
    mean = c.mean(axis=0)
    _, s, vt = np.linalg.svd(c - mean, full_matrices=False)
    s = s / math.sqrt(len(c) - 1)
    proj = vt.T / (s + eps_rel * s[0])
    return mean.astype(np.float32), proj.astype(np.float32)


class Encoder(Protocol):
    """What the localizer needs of an encoder.

    ``encode(v)`` is ``encode_normalised(normalise(v))``. The two halves are apart so that
    the localizer normalises a live image once and turns the normalised image for its
    heading search: the normalisation is rotation invariant away from the border, and it
    costs more than the network.
    """

    code_dim: int
    """Length D of a code."""

    def encode(self, images_u8: npt.ArrayLike) -> F32:
        """Codes of greyscale views (B, H, W) uint8 -> (B, D) float32, unit L2 norm."""
        ...

    def normalise(self, images_u8: npt.ArrayLike) -> F32:
        """Views (B, H, W) uint8 as the encoder's input normalisation maps them, (B, H, W)."""
        ...

    def encode_normalised(self, images: npt.ArrayLike) -> F32:
        """Codes of views already normalised (`normalise`), (B, H, W) -> (B, D)."""
        ...


class OnnxEncoder:
    """The trained encoder, run by onnxruntime.

    Args:
        path: The exported ``encoder.onnx`` (input ``images`` (B, 1, H, W) float32 in [0, 1],
            output ``code`` (B, D)).
        threads: Intra-op threads of the session (1 for a predictable on-board latency).
        batch: Largest batch passed to the session at once.
    """

    def __init__(self, path: Path | str, threads: int = 1, batch: int = 64) -> None:
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such encoder file")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self._session = ort.InferenceSession(
                str(path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InputError(f"{path}: expected an ONNX encoder ({first})") from None
        inp = self._session.get_inputs()[0]
        self._input = inp.name
        self.input_hw = (int(inp.shape[2]), int(inp.shape[3]))
        self.code_dim = int(self._session.get_outputs()[0].shape[1])
        meta = self._session.get_modelmeta().custom_metadata_map
        self.input_norm = meta.get(ONNX_NORM_KEY, "unit")
        if self.input_norm not in INPUT_NORMS:
            raise InputError(f"{path}: unknown input normalisation {self.input_norm!r}")
        self.batch = batch
        self.path = path

    def encode(self, images_u8: npt.ArrayLike) -> F32:
        """Codes of greyscale views (B, H, W) uint8 -> (B, D) float32, unit L2 norm."""
        return self.encode_normalised(self.normalise(images_u8))

    def normalise(self, images_u8: npt.ArrayLike) -> F32:
        """Views (B, H, W) uint8 as the network's input (`preprocess`), (B, H, W) float32."""
        return preprocess(images_u8, self.input_norm)[:, 0]

    def encode_normalised(self, images: npt.ArrayLike) -> F32:
        """Codes of views already normalised (`normalise`), (B, H, W) float32 -> (B, D)."""
        x = np.asarray(images, np.float32)
        x = x[None, None] if x.ndim == 2 else x[:, None]
        if x.shape[2:] != self.input_hw:
            raise ValueError(f"encoder expects {self.input_hw} images, got {x.shape[2:]}")
        out = [
            self._session.run(None, {self._input: x[i : i + self.batch]})[0]
            for i in range(0, len(x), self.batch)
        ]
        return l2_normalise(np.concatenate(out) if out else np.zeros((0, self.code_dim)))


class PcaEncoder:
    """PCA on small standardised views: the baseline the autoencoder must beat.

    Each view is (optionally) preprocessed as the network's input is (`preprocess`'s
    `norm`; ``unit``, the default, is the plain baseline), shrunk with area averaging to
    `small_hw`, standardised (zero mean, unit standard deviation), projected on the
    principal components of the training views, and L2-normalised.
    """

    def __init__(
        self, mean: F32, components: F32, small_hw: tuple[int, int], norm: str = "unit"
    ) -> None:
        if norm not in INPUT_NORMS:
            raise ValueError(f"norm must be one of {INPUT_NORMS}, got {norm!r}")
        self.mean = np.asarray(mean, np.float32)
        self.components = np.asarray(components, np.float32)  # (D, h*w)
        self.small_hw = small_hw
        self.norm = norm
        self.code_dim = int(self.components.shape[0])

    @staticmethod
    def _small(images: npt.ArrayLike, small_hw: tuple[int, int], norm: str | None = "unit") -> F32:
        """Shrunk, standardised views, (B, h * w).

        `norm` None: `images` are normalised already (float32); else uint8 views, each
        normalised (`preprocess`) as it is shrunk.
        """
        x = np.asarray(images)
        if x.ndim == 2:
            x = x[None]
        h, w = small_hw
        out = np.empty((len(x), h * w), np.float32)
        for k, im in enumerate(x):
            v = im if norm is None else preprocess(im, norm)[0, 0]
            out[k] = cv2.resize(v, (w, h), interpolation=cv2.INTER_AREA).reshape(-1)
        out -= out.mean(axis=1, keepdims=True)
        std = out.std(axis=1, keepdims=True)
        return np.divide(out, std, out=np.zeros_like(out), where=std > 1e-6)

    @classmethod
    def fit(
        cls,
        images_u8: npt.ArrayLike,
        code_dim: int = 256,
        small_hw: tuple[int, int] = (40, 80),
        norm: str = "unit",
    ) -> PcaEncoder:
        """Fit on views (N, H, W) uint8; keeps min(code_dim, N) components."""
        x = cls._small(images_u8, small_hw, norm)
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        return cls(mean, vt[: min(code_dim, len(vt))], small_hw, norm)

    def encode(self, images_u8: npt.ArrayLike) -> F32:
        """Codes of greyscale views (B, H, W) uint8 -> (B, D) float32, unit L2 norm."""
        return self.encode_normalised(self.normalise(images_u8))

    def normalise(self, images_u8: npt.ArrayLike) -> F32:
        """Views (B, H, W) uint8 under the input normalisation (`preprocess`), float32."""
        x = np.asarray(images_u8)
        return preprocess(x[None] if x.ndim == 2 else x, self.norm)[:, 0]

    def encode_normalised(self, images: npt.ArrayLike) -> F32:
        """Codes of views already normalised (`normalise`), (B, H, W) float32 -> (B, D)."""
        x = self._small(np.asarray(images, np.float32), self.small_hw, None)
        return l2_normalise((x - self.mean) @ self.components.T)

    def save(self, path: Path | str) -> Path:
        """Write as .npz (mean, components, small_hw, norm)."""
        path = Path(path)
        with path.open("wb") as f:
            np.savez(
                f,
                mean=self.mean,
                components=self.components,
                small_hw=np.asarray(self.small_hw, np.int64),
                norm=np.asarray(self.norm),
            )
        return path

    @classmethod
    def load(cls, path: Path | str) -> PcaEncoder:
        """Read a file written by `save` (one without a norm is ``unit``)."""
        path = Path(path)
        try:
            with np.load(path) as d:
                norm = str(d["norm"]) if "norm" in d.files else "unit"
                return cls(
                    d["mean"],
                    d["components"],
                    (int(d["small_hw"][0]), int(d["small_hw"][1])),
                    norm,
                )
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: expected a PCA encoder .npz ({exc})") from None


def open_encoder(path: Path | str, threads: int = 1) -> Encoder:
    """An encoder from its file: ``*.onnx`` (autoencoder) or ``*.npz`` (PCA)."""
    path = Path(path)
    if path.suffix == ".onnx":
        return OnnxEncoder(path, threads=threads)
    if path.suffix == ".npz":
        return PcaEncoder.load(path)
    raise InputError(f"{path}: expected an encoder file ending in .onnx or .npz")
