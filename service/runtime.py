"""The runtime names the service uses, imported here and nowhere else in the service, and the
modes the service offers."""

from __future__ import annotations

from ogm_infer import (MODES, OUTPUT_FRAMES, NonMonotonicTimestamp, PoseJump, StreamConfig,
                       StreamError, StreamingPredictor, __version__)
from ogm_infer.allocator import cap_malloc_arenas, keep_freed_memory
from ogm_infer.backends import PRECISIONS, SessionConfig
from ogm_infer.errors import (BackendUnavailable, ConfigError, ConfigMismatch, InputError,
                              OGMError)
from ogm_infer.exported_model import SHIPPED_MODELS_DIR, resolve_export_dir, shipped_models
from ogm_infer.geometry import GridSpec, Pose2D, to_ros_occupancy
from ogm_infer.pose_bounds import PoseOutOfBounds, check_pose_bounds
from ogm_infer.sensor import SensorSetup, SetupOutsideLimits

__all__ = ["MODES", "OUTPUT_FRAMES", "PRECISIONS", "SHIPPED_MODELS_DIR", "BackendUnavailable",
           "ConfigError", "ConfigMismatch", "GridSpec", "InputError", "NonMonotonicTimestamp",
           "OGMError", "Pose2D", "PoseJump", "PoseOutOfBounds", "SensorSetup", "SessionConfig", "SetupOutsideLimits", "StreamConfig",
           "StreamError", "StreamingPredictor", "__version__", "cap_malloc_arenas",
           "check_pose_bounds", "keep_freed_memory", "resolve_export_dir", "shipped_models", "to_ros_occupancy"]
