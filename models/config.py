"""Model configuration: which of the paper's twelve networks, and how wide.

The defaults are the paper's sizes (Sec. 4): 256 x 256 grids, an encoder of two conv + max-pool
layers down to 64 x 64 x 32, a Core RNN of four ConvLSTM layers. Widths are configurable so that
tiny models run in tests and reduced-scale models train on a laptop CPU; the grid always shrinks
by 4 in the encoder, so recurrent state is ``(grid_rows / 4, grid_cols / 4)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ogm_infer.advection import COMPENSATION_PRIORS, FED_BACK_FEATURES, rule_conflict
from ogm_infer.config_dict import DictConfig, from_dict
from ogm_infer.errors import ConfigError
from ogm_infer.export_format import MODEL_KINDS
from ogm_infer.features import KINDS as FEATURE_KINDS

from .options import check_choices, option
from .retired import without_retired

DOWNSAMPLE = 4  # two conv + max-pool layers of stride 2
# Removed options that recorded configurations may still carry, at their inert value.
RETIRED = {"fed_back_input": "probability"}


@dataclass(frozen=True)
class ModelConfig(DictConfig):
    """One network of Table 1; each field's help says what it sets. ``learner_skip``,
    ``fed_back_features`` and ``compensation_prior`` are not in the paper: docs/TRAINING.md ("A
    skip connection in the learner", "Constant velocity inside the step") measured them, and
    the runtime runs each (the export records them)."""

    kind: str = option("diff2", choices=MODEL_KINDS,
                       help="architecture: ED, ED-Di, Diff.1 or Diff.2 (paper Table 1)")
    features: str = option("diff", choices=FEATURE_KINDS,
                           help="motion features: none = Base, farneback = Ext1, diff = Ext2")
    grid_rows: int = option(256, from_dataset=True, help="grid rows (the dataset's grid_spec)")
    grid_cols: int = option(256, from_dataset=True, help="grid columns (the dataset's grid_spec)")
    encoder_channels: tuple[int, int] = option(
        (16, 32), metavar=("C1", "C2"),
        help="widths of the two conv + pool layers; the second is the encoder's output width "
             "(the motion-feature encoder has the same widths)")
    core_channels: int = option(32, help="width of each Core RNN ConvLSTM layer")
    core_layers: int = option(4, help="Core RNN ConvLSTM layers")
    kernel_size: int = option(3, help="convolution kernel of the encoder, Core RNN and decoder "
                                      "(odd)")
    classifier_channels: int = option(16, help="hidden width of the Diff classifier (two convs "
                                               "for Diff.1, one full-resolution ConvLSTM for "
                                               "Diff.2)")
    classifier_kernel: int = option(3, help="the Diff classifier's kernel (odd)")
    tau_i: int = option(10, help="observed (init-phase) steps")
    tau_p: int = option(10, help="predicted steps")
    learner_skip: bool = option(
        False, help="Diff learner with a full-resolution skip into its decoder: its last "
                    "upsampling keeps encoder_channels[0] channels, the step's grid and motion "
                    "features are stacked onto them, two 3x3 convolutions make the compensation "
                    "(not in the paper)")
    fed_back_features: str = option(
        "input", choices=FED_BACK_FEATURES,
        help="a Diff Ext2 model's motion features on fed-back steps: input, the two-channel "
             "difference of the fed-back inputs (the paper); advected, constant velocity's "
             "change from the step's input frame to its target frame (ogm_infer.advection)")
    compensation_prior: str = option(
        "none", choices=COMPENSATION_PRIORS,
        help="constant_velocity adds constant velocity's signed change from each step's input "
             "frame to its target frame to a Diff model's learned compensation (clipped to "
             "[-1, 1]) before the classifier, on every step after the first (a dropped scan's "
             "fill step gets none); none is the paper")

    def __post_init__(self) -> None:
        # Accept lists (from JSON) for the tuple field while staying frozen.
        object.__setattr__(self, "encoder_channels", tuple(int(c) for c in self.encoder_channels))
        check_choices(self)
        for name in ("grid_rows", "grid_cols"):
            v = getattr(self, name)
            if v <= 0 or v % DOWNSAMPLE:
                raise ConfigError(f"{name} must be a positive multiple of {DOWNSAMPLE}, got {v}")
        if len(self.encoder_channels) != 2 or min(self.encoder_channels) <= 0:
            raise ConfigError(f"encoder_channels must be two positive widths, got {self.encoder_channels}")
        for name in ("core_channels", "core_layers", "classifier_channels", "tau_i", "tau_p"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.learner_skip and self.kind not in ("diff1", "diff2"):
            raise ConfigError(f"learner_skip is a Diff learner's option; kind {self.kind!r} has none")
        conflict = rule_conflict(self.is_diff, self.features, self.fed_back_features,
                                 self.compensation_prior)
        if conflict:
            raise ConfigError(conflict)
        for name in ("kernel_size", "classifier_kernel"):
            v = getattr(self, name)
            if v <= 0 or v % 2 == 0:
                raise ConfigError(f"{name} must be a positive odd number, got {v}")

    @classmethod
    def from_dict(cls, d: Any) -> ModelConfig:
        return from_dict(cls, without_retired(d, RETIRED, cls.__name__))

    @property
    def is_diff(self) -> bool:
        return self.kind in ("diff1", "diff2")

    @property
    def uses_features(self) -> bool:
        return self.features != "none"

    @property
    def feedback(self) -> str:
        """The prediction-phase input (:mod:`ogm_infer.timing`): the model's own prediction
        (eq. 8) for every configuration except ED / ED-Di Base, which get blank grids (eq. 7)."""
        return "prediction" if self.is_diff or self.uses_features else "blank"

    @property
    def dilations(self) -> tuple[int, ...]:
        """Dilation of Core RNN layer k (0-based): k + 1 for ED-Di, 1 otherwise."""
        if self.kind == "ed_di":
            return tuple(range(1, self.core_layers + 1))
        return (1,) * self.core_layers

    @property
    def state_shape(self) -> tuple[int, int]:
        return (self.grid_rows // DOWNSAMPLE, self.grid_cols // DOWNSAMPLE)

    @property
    def name(self) -> str:
        """The paper's name, e.g. ``Diff.2 Ext2``."""
        model = {"ed": "ED", "ed_di": "ED-Di", "diff1": "Diff.1", "diff2": "Diff.2"}[self.kind]
        cfg = {"none": "Base", "farneback": "Ext1", "diff": "Ext2"}[self.features]
        return f"{model} {cfg}"
