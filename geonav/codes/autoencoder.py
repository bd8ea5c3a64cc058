"""The convolutional autoencoder of paper section III-B (torch; training side only).

Encoder: five stride-2 convolutions, each followed by BatchNorm and an activation, with
doubling widths, then a linear layer to the code (D = 1000 in the paper). Decoder, mirrored:
a linear layer back to the last encoder width at 1/32 of the input size (BatchNorm,
activation), then five stages that each upsample x2 (nearest) and convolve: the first four
halve the width and add BatchNorm and the activation; the fifth reaches the input size with
one channel and a sigmoid, so the reconstruction is in [0, 1] like the input. (The paper:
"the number of channels is halved in each layer until an output greyscale image ... is
generated"; a sixth, full-resolution conv stage would cost ~30% more time per step on CPU.)

Loss (paper): photometric MSE between input and reconstruction, plus `skip_weight` (0.01)
times the sum of the MSEs between each encoder layer's output and the decoder stage of the
same shape ("skip losses", after Hou et al. 2017), which pushes the decoder to undo the
encoder layer by layer.

Only `geonav.codes.autoencoder` and `geonav.codes.train` import torch; the on-board path
runs the exported encoder through onnxruntime (`geonav.codes.encoder.OnnxEncoder`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from geonav.codes.encoder import INPUT_NORMS

logger = logging.getLogger(__name__)

ACTIVATIONS = ("relu", "leaky_relu")
LEAKY_SLOPE = 0.2
"""Negative slope of ``leaky_relu`` (as in Hou et al.'s DFC-VAE)."""


@dataclass(frozen=True, slots=True)
class AutoencoderConfig:
    """Architecture and training recipe of the autoencoder; the defaults are the paper's."""

    channels: tuple[int, ...] = (64, 128, 256, 512, 1024)
    """Output widths of the stride-2 encoder convolutions [channels]; the decoder mirrors them."""
    code_dim: int = 1000
    """Length D of the code (bottleneck) [-]."""
    kernel_size: int = 3
    """Side of every convolution kernel [px], odd."""
    activation: str = "relu"
    """Nonlinearity after each BatchNorm: ``relu`` or ``leaky_relu``."""
    skip_weight: float = 0.01
    """Weight of the summed encoder/decoder skip losses against the photometric loss [-]."""
    lr: float = 1e-4
    """Adam learning rate [-]."""
    batch_size: int = 32
    """Views per optimizer step and process [images]."""
    epochs: int = 20
    """Passes over the training views [-]."""
    input_hw: tuple[int, int] = (160, 320)
    """Input view height and width [px]; each must be divisible by 2 ** len(channels)."""
    val_fraction: float = 0.1
    """Share of stations held out for validation [-]."""
    seed: int = 0
    """Seed of weight initialisation, shuffling and the validation split."""
    weight_decay: float = 0.0
    """Adam L2 weight decay [-]."""
    patience: int | None = None
    """Stop when the model selection score (`geonav.codes.train.train_autoencoder`'s `score_fn`)
    has not improved for this many evaluations; None trains every epoch [-]."""
    input_norm: str = "unit"
    """Input normalisation (`geonav.codes.encoder.INPUT_NORMS`): ``unit`` = v / 255 as the paper;
    ``lcn`` = local contrast normalisation, invariant to exposure and vignetting; ``grad`` =
    the locally normalised gradient magnitude, which keeps edges and drops tone."""
    augment: bool = False
    """Denoising: feed each training view relit under a random lighting condition with
    sensor effects (`geonav.imaging.augment.augment_views`) and reconstruct the clean view."""
    augment_tilt_deg: float = 0.0
    """With `augment`, also tilt each training view by up to this roll and pitch
    (`geonav.imaging.augment.geometric_jitter`) [deg]."""
    augment_scale: float = 0.0
    """With `augment`, also change each training view's ground scale by up to this fraction
    (an altitude error) [-]."""
    score_every: int | None = None
    """Also evaluate that score every this many optimizer steps, not only at epoch ends
    [steps]; None: at epoch ends only."""

    def __post_init__(self) -> None:
        if not self.channels or any(int(c) < 1 for c in self.channels):
            raise ValueError(f"channels must be positive widths, got {self.channels=}")
        if self.code_dim < 1:
            raise ValueError(f"code_dim must be >= 1, got {self.code_dim=}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd and positive, got {self.kernel_size=}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {self.activation=}")
        if not (math.isfinite(self.skip_weight) and self.skip_weight >= 0):
            raise ValueError(f"skip_weight must be >= 0, got {self.skip_weight=}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be positive, got {self.lr=}")
        if self.batch_size < 1 or self.epochs < 1:
            raise ValueError(
                f"batch_size and epochs must be >= 1, got {self.batch_size=}, {self.epochs=}"
            )
        step = 2 ** len(self.channels)
        if len(self.input_hw) != 2 or any(s < step or s % step for s in self.input_hw):
            raise ValueError(f"input_hw must be two multiples of {step}, got {self.input_hw=}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction=}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay=}")
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"patience must be >= 1 or None, got {self.patience=}")
        if self.input_norm not in INPUT_NORMS:
            raise ValueError(f"input_norm must be one of {INPUT_NORMS}, got {self.input_norm=}")
        if not (0 <= self.augment_tilt_deg <= 10 and 0 <= self.augment_scale < 0.5):
            raise ValueError(
                "augment_tilt_deg must be in [0, 10] and augment_scale in [0, 0.5), got "
                f"{self.augment_tilt_deg=}, {self.augment_scale=}"
            )
        if self.score_every is not None and self.score_every < 1:
            raise ValueError(f"score_every must be >= 1 or None, got {self.score_every=}")

    @property
    def bottom_hw(self) -> tuple[int, int]:
        """Feature-map size after the last encoder convolution [px]."""
        step = 2 ** len(self.channels)
        return self.input_hw[0] // step, self.input_hw[1] // step


_CPU = AutoencoderConfig(
    channels=(8, 16, 32, 64, 128),
    code_dim=256,
    lr=1e-3,
    batch_size=32,
    epochs=6,
    patience=4,
    score_every=25,
    input_norm="lcn",
)


PRESETS: dict[str, AutoencoderConfig] = {
    # As published: 320x160 grey in, widths 64..1024 (the decoder's linear layer maps the code
    # to 1024 channels), D = 1000, Adam lr 1e-4, 20 epochs, batch 32.
    "paper": AutoencoderConfig(),
    # Trains the first 150 m of a path (about 6,300 views) on 2 CPU cores in about 10 minutes:
    # measured 15.6 ms per view and epoch with torch.set_num_threads(2) (channels_last, val
    # included), so 6,300 views x 6 epochs ~ 9.8 min. Six epochs instead of twenty, so a 10x
    # larger learning rate: the small BatchNorm net is stable at 1e-3, and at 1e-4 its loss
    # falls visibly slower over the few hundred steps it gets.
    # Model selection by held-out retrieval of live views under the six lighting conditions
    # with sensor effects (see geonav.map_train), scored every 25 steps from the
    # initialisation on, stopping 4 scores after the best. Local contrast normalisation:
    # with v / 255 inputs the trained codes collapse under the camera's vignetting, with
    # LCN they do not.
    "cpu": _CPU,
    # For maps years older than the flight: the `cpu` recipe on edges (the locally
    # normalised gradient magnitude, `geonav.codes.encoder.gradient_magnitude`), trained as
    # a denoiser: each view relit under a random condition with sensor effects, tilted by
    # up to 0.3 deg (0.2 m on the ground at 40 m) and scaled by up to 3% (1.2 m of
    # altitude), reconstructing the clean view.
    "cpu-dates": replace(
        _CPU, input_norm="grad", augment=True, augment_tilt_deg=0.3, augment_scale=0.03
    ),
    # For tests only.
    "tiny": AutoencoderConfig(
        channels=(4, 8, 8, 16, 16), code_dim=32, lr=2e-2, batch_size=8, epochs=2
    ),
}


def _act(name: str) -> nn.Module:
    return nn.LeakyReLU(LEAKY_SLOPE) if name == "leaky_relu" else nn.ReLU()


def _conv_block(c_in: int, c_out: int, k: int, stride: int, act: str) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride=stride, padding=k // 2, bias=False),
        nn.BatchNorm2d(c_out),
        _act(act),
    )


class Encoder(nn.Module):
    """Views to raw (not normalised) codes.

    Shape:
        x: (B, 1, H, W) float32 in [0, 1]. Output of `forward`: (B, D).
    """

    def __init__(self, config: AutoencoderConfig) -> None:
        super().__init__()
        c, k = config.channels, config.kernel_size
        widths = (1, *c)
        self.convs = nn.ModuleList(
            _conv_block(widths[i], widths[i + 1], k, 2, config.activation) for i in range(len(c))
        )
        h, w = config.bottom_hw
        self.fc = nn.Linear(c[-1] * h * w, config.code_dim)

    def features(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The code and every convolution layer's output, shallowest first."""
        feats = []
        for block in self.convs:
            x = block(x)
            feats.append(x)
        return self.fc(torch.flatten(x, 1)), feats

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw code (B, D) of views (B, 1, H, W) in [0, 1]."""
        return self.features(x)[0]


class Decoder(nn.Module):
    """Codes back to views, mirroring `Encoder`.

    Shape:
        code: (B, D). Output of `forward`: (B, 1, H, W) in [0, 1], plus the stage outputs.
    """

    def __init__(self, config: AutoencoderConfig) -> None:
        super().__init__()
        c, k = config.channels, config.kernel_size
        self.bottom_shape = (c[-1], *config.bottom_hw)
        self.fc = nn.Linear(config.code_dim, math.prod(self.bottom_shape))
        self.bottom = nn.Sequential(nn.BatchNorm2d(c[-1]), _act(config.activation))
        # Stage i < n-1 upsamples to the size of encoder layer n-2-i and takes its width; the
        # last stage reaches the input size with one channel (no BatchNorm; a sigmoid follows).
        outs = [*reversed(c[:-1])]
        ins = [c[-1], *outs[:-1]]
        self.stages = nn.ModuleList(
            nn.Sequential(
                nn.Upsample(scale_factor=2, mode="nearest"),
                *_conv_block(ci, co, k, 1, config.activation),
            )
            for ci, co in zip(ins, outs, strict=True)
        )
        self.out = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="nearest"),
            nn.Conv2d(c[0], 1, k, padding=k // 2),
        )

    def forward(self, code: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Reconstruction and the decoder features, deepest (bottom) first."""
        x = self.bottom(self.fc(code).view(-1, *self.bottom_shape))
        feats = [x]
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return torch.sigmoid(self.out(x)), feats


class Autoencoder(nn.Module):
    """Encoder plus decoder, with the paper's loss.

    `forward` returns ``(reconstruction, encoder_features, decoder_features)`` where
    ``decoder_features[k]`` has the shape of ``encoder_features[k]`` (encoder layer k, shallowest
    first), so the skip losses pair them index by index.

    Shape:
        x: (B, 1, H, W) float32 in [0, 1]; reconstruction: the same.
    """

    def __init__(self, config: AutoencoderConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)

    def forward(
        self, x: torch.Tensor
    ) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """Reconstruction, encoder features and shape-matched decoder features."""
        code, enc = self.encoder.features(x)
        recon, dec = self.decoder(code)
        return recon, enc, dec[::-1]

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(total, photometric, skip) losses of a batch; total = photometric + w * skip."""
        recon, enc, dec = self(x)
        return loss_terms(x, recon, enc, dec, self.config.skip_weight)


def loss_terms(
    x: torch.Tensor,
    recon: torch.Tensor,
    enc: list[torch.Tensor],
    dec: list[torch.Tensor],
    skip_weight: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, photometric, skip) from a forward pass's outputs (also used under DDP).

    photometric is the MSE between `x` and `recon`; skip is the sum over layers of the MSE
    between matching encoder and decoder features.
    """
    photometric = F.mse_loss(recon, x)
    skip = torch.stack([F.mse_loss(d, e) for e, d in zip(enc, dec, strict=True)]).sum()
    return photometric + skip_weight * skip, photometric, skip
