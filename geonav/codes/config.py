"""The autoencoder's architecture and training recipes, without torch.

`AutoencoderConfig` and the named `PRESETS` (what ``geonav map train --preset`` offers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from geonav.codes.encoder import INPUT_NORMS

ACTIVATIONS = ("relu", "leaky_relu")
"""The encoder's and decoder's nonlinearities."""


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
