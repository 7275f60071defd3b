"""ogm-infer runtime: occupancy grid map prediction without torch.

Importing this package (and everything it imports) must never import torch; the runtime image
ships without it. See ``ogm_infer.geometry`` for the one definition of grid and pose conventions.

What a caller uses is named here (``__all__``): a stream (:class:`StreamingPredictor`, its
:class:`StreamConfig`, what a push returns), the model it runs and where models are found, the
configuration a caller may state, and the errors it may catch. The modules behind them are
public too; their underscore names are not.
"""

from .backends import SessionConfig
from .errors import (BackendUnavailable, ConfigError, ConfigMismatch, FormatError, InputError,
                     InvalidGrid, InvalidPose, InvalidScan, InvalidTimestamp,
                     NonMonotonicTimestamp, OGMError, PoseJump, StreamError)
from .export_format import ExportFormatError, ModelMetadata
from .exported_model import (DEFAULT_MODEL, SHIPPED_MODELS_DIR, ExportedModel, InvalidModelInput,
                             UnknownModelError, resolve_export_dir, shipped_models)
from .features import FarnebackParams
from .formulation import MODES
from .geometry import GridSpec, Pose2D
from .scan_to_grid import GridFrame, PreprocessConfig, SensorSetup
from .stream import OUTPUT_FRAMES, Forecast, PushResult, StreamConfig, StreamingPredictor

__version__ = "0.1.0"

__all__ = [
    # a stream
    "StreamingPredictor", "StreamConfig", "Forecast", "PushResult", "MODES", "OUTPUT_FRAMES",
    # the model and where models are found
    "ExportedModel", "ModelMetadata", "SessionConfig", "shipped_models", "resolve_export_dir",
    "DEFAULT_MODEL", "SHIPPED_MODELS_DIR",
    # configuration and input a caller states
    "GridSpec", "Pose2D", "GridFrame", "PreprocessConfig", "SensorSetup", "FarnebackParams",
    # errors
    "OGMError", "InputError", "ConfigError", "FormatError", "ConfigMismatch",
    "BackendUnavailable", "ExportFormatError", "UnknownModelError", "InvalidModelInput",
    "StreamError", "InvalidScan", "InvalidGrid", "InvalidPose", "InvalidTimestamp",
    "NonMonotonicTimestamp", "PoseJump",
    "__version__",
]
