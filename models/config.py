"""Model configuration: which of the paper's twelve networks, and how wide.

The defaults are the paper's sizes (Sec. 4): 256 x 256 grids, an encoder of two conv + max-pool
layers down to 64 x 64 x 32, a Core RNN of four ConvLSTM layers. Widths are configurable so that
tiny models run in tests and reduced-scale models train on a laptop CPU; the grid always shrinks
by 4 in the encoder, so recurrent state is ``(grid_rows / 4, grid_cols / 4)``.
"""

from __future__ import annotations

from dataclasses import dataclass

from ogm_infer.advection import rule_conflict
from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import ConfigError
from ogm_infer.export_format import MODEL_KINDS
from ogm_infer.features import KINDS as FEATURE_KINDS

DOWNSAMPLE = 4  # two conv + max-pool layers of stride 2
FED_BACK_INPUTS = ("probability", "compensated", "advected")


@dataclass(frozen=True)
class ModelConfig(DictConfig):
    """One network of Table 1.

    ``kind`` picks the architecture (ED, ED-Di, Diff.1, Diff.2), ``features`` the motion features
    (``none`` = Base, ``farneback`` = Ext1, ``diff`` = Ext2). ``encoder_channels`` are the widths
    of the two conv + pool layers (the second is the encoder's output width; the motion-feature
    encoder has the same widths), ``core_channels`` the width of each of the ``core_layers``
    ConvLSTM layers, ``classifier_channels`` the hidden width of the Diff classifier (two convs
    for Diff.1, one full-resolution ConvLSTM for Diff.2).

    ``learner_skip`` (not in the paper) gives the Diff learner's decoder a full-resolution skip:
    its last upsampling keeps ``encoder_channels[0]`` channels, the step's own grid and motion
    features are stacked onto them, and two 3x3 convolutions make the compensation. Without it
    the compensation is drawn from a stride-4 state alone, which cannot place a signed field one
    cell wide (docs/TRAINING.md, "A skip connection in the learner").

    ``fed_back_input`` (Diff models; anything but ``probability`` is a training-side probe, not
    in the paper) is what a fed-back step takes: ``probability``, the classifier's previous
    output (the paper's eq. 8); ``compensated``, the previous step's input plus its compensation,
    clipped to [0, 1], so that the learner's difference chain runs on its own extrapolated grid;
    ``advected``, constant-velocity extrapolation of the last observed grid by the Farneback flow
    of the last observed pair (``ogm_evaluation.baselines``), so that the networks refine
    a motion instead of having to produce one (docs/TRAINING.md, "Where a mover is lost").
    The ``fed_back_input`` probes run on segments only: the stream trainer and ``ogm-export``
    refuse them, since the runtime's step loop feeds back the probability.
    ``fed_back_features`` (Diff Ext2 models, not in the paper; :mod:`ogm_infer.advection`):
    ``input``, the two-channel difference of the fed-back inputs (the paper); ``advected``,
    constant velocity's change from a fed-back step's input frame to its target frame, so that
    the learner is handed where the mover goes while the classifier still gets its own
    probability back. The runtime runs both (the export records it).
    ``compensation_prior`` (Diff models, not in the paper): ``constant_velocity`` adds constant
    velocity's signed change from each step's input frame to its target frame to the learned
    compensation (clipped to [-1, 1]) before the classifier, on every step after the first: from
    the step's input and the one before it on observed steps, from the last observed pair on
    fed-back steps (:mod:`ogm_infer.advection`); the learner then only corrects a motion. A
    dropped scan's fill step (streams) gets none. The runtime runs it (the export records it).
    """

    kind: str = "diff2"
    features: str = "diff"
    grid_rows: int = 256
    grid_cols: int = 256
    encoder_channels: tuple[int, int] = (16, 32)
    core_channels: int = 32
    core_layers: int = 4
    kernel_size: int = 3
    classifier_channels: int = 16
    classifier_kernel: int = 3
    tau_i: int = 10
    tau_p: int = 10
    learner_skip: bool = False
    fed_back_input: str = "probability"
    fed_back_features: str = "input"
    compensation_prior: str = "none"

    def __post_init__(self) -> None:
        # Accept lists (from JSON) for the tuple field while staying frozen.
        object.__setattr__(self, "encoder_channels", tuple(int(c) for c in self.encoder_channels))
        if self.kind not in MODEL_KINDS:
            raise ConfigError(f"model kind {self.kind!r} unknown; expected one of {MODEL_KINDS}")
        if self.features not in FEATURE_KINDS:
            raise ConfigError(f"features {self.features!r} unknown; expected one of {FEATURE_KINDS}")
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
        if self.fed_back_input not in FED_BACK_INPUTS:
            raise ConfigError(f"fed_back_input {self.fed_back_input!r} unknown; expected one of "
                              f"{FED_BACK_INPUTS}")
        conflict = rule_conflict(self.is_diff, self.features, self.fed_back_features,
                                 self.compensation_prior)
        if conflict:
            raise ConfigError(conflict)
        if self.fed_back_input != "probability" and not self.is_diff:
            raise ConfigError(f"fed_back_input {self.fed_back_input!r} is a Diff model's probe; "
                              f"kind {self.kind!r} has none")
        for name in ("kernel_size", "classifier_kernel"):
            v = getattr(self, name)
            if v <= 0 or v % 2 == 0:
                raise ConfigError(f"{name} must be a positive odd number, got {v}")

    @property
    def feedback_probe(self) -> str | None:
        """The training-side feedback probe this model was trained with (a ``fed_back_input``
        other than the paper's probability), None when the runtime can run it."""
        if self.fed_back_input == "probability":
            return None
        return f"fed_back_input={self.fed_back_input!r}"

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
