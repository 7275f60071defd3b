"""ogm-serve: the HTTP service over the streaming runtime (FastAPI + uvicorn).

Never imports torch; the runtime image has none. What callers use: :func:`create_app` (the
application factory), :class:`ServiceSettings` (its configuration), :func:`main` (the
``ogm-serve`` entry point), :class:`ModelCatalog` (the models it offers), :data:`MODES` (the
stream modes it accepts), and :mod:`ogm_service.codec` for clients in Python (the wire forms).
"""

from . import codec
from .app import create_app
from .catalog import ModelCatalog
from .cli import main
from .runtime import MODES
from .settings import ModelSource, ServiceSettings, SettingsError

__all__ = ["MODES", "ModelCatalog", "ModelSource", "ServiceSettings", "SettingsError", "codec",
           "create_app", "main"]
