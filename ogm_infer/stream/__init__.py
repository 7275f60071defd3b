"""The stream: a :class:`StreamingPredictor` per car and sensor, its configuration, what a push
returns, and the modes that run it (see :mod:`ogm_infer.stream.predictor`)."""

from ..formulation import MODES
from .config import OUTPUT_FRAMES, StreamConfig
from .forecast import Forecast
from .predictor import StreamingPredictor
from .push_result import PushResult
from .state import StreamState

__all__ = ["MODES", "OUTPUT_FRAMES", "Forecast", "PushResult", "StreamConfig", "StreamState",
           "StreamingPredictor"]
