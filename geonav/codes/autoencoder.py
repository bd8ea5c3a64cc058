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

import torch
import torch.nn.functional as F
from torch import nn

from geonav.codes.config import AutoencoderConfig

logger = logging.getLogger(__name__)

LEAKY_SLOPE = 0.2
"""Negative slope of ``leaky_relu`` (as in Hou et al.'s DFC-VAE)."""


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
