"""ogm-serve: the HTTP service over the streaming runtime (FastAPI + uvicorn).

Never imports torch; the runtime image has none. What callers use: :func:`create_app` (the
application factory), :class:`ServiceSettings` (its configuration), :class:`ModelCatalog` (the
models it offers), :data:`MODES` (the stream modes it accepts), and :mod:`ogm_service.codec` for
clients in Python (the wire forms). The ``ogm-serve`` entry point is ``ogm_service.cli.main``,
not imported here, so that ``python -m ogm_service.cli`` runs the module once.
"""

from . import codec
from .app import create_app
from .catalog import ModelCatalog
from .runtime import MODES
from .settings import ModelSource, ServiceSettings, SettingsError

__all__ = ["MODES", "ModelCatalog", "ModelSource", "ServiceSettings", "SettingsError", "codec",
           "create_app"]
