"""``ogm-serve``: run the HTTP service with uvicorn.

Settings come from defaults, then ``OGM_*`` environment variables, then flags. Bearer tokens are
read from ``OGM_TOKEN`` or a token file (``--token-file`` / ``OGM_TOKEN_FILE``, ``name:token``
lines), never from a flag, so that they do not show in the process list.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path
from typing import Sequence

from .runtime import MODES, PRECISIONS, BackendUnavailable, cap_malloc_arenas, keep_freed_memory
from .settings import ModelSource, ServiceSettings, SettingsError, read_token_file

log = logging.getLogger("ogm_service")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ogm-serve", description="Serve occupancy grid forecasts over HTTP (FastAPI + "
        "uvicorn). Every flag also reads OGM_<NAME> from the environment (flags win).")
    # Defaults are None so that an absent flag leaves the environment's value in place.
    p.add_argument("--host", help="bind address (default 127.0.0.1: loopback only)")
    p.add_argument("--port", type=int, help="TCP port (default 8000)")
    p.add_argument("--model", "--model-dir", dest="model_dir", action="append",
                   metavar="[NAME=]DIR|SHIPPED",
                   help="export directory of ogm-export, or a shipped model's name (default, "
                        "realtime); repeat to serve several models, the first is the default "
                        "(OGM_MODEL_DIR, os.pathsep-separated; default: every shipped model, "
                        "'default' first)")
    p.add_argument("--mode", dest="default_mode", choices=MODES,
                   help="default stream mode (default: each model's own, from its formulation)")
    p.add_argument("--backend", help="runtime backend: auto (default: OpenVINO bf16 where the "
                                     "CPU has bf16 in hardware, onnxruntime fp32 elsewhere), "
                                     "onnxruntime or openvino")
    p.add_argument("--precision", choices=PRECISIONS,
                   help="run-time precision (default: auto with --backend auto, fp32 with a "
                        "named backend)")
    p.add_argument("--threads", type=int, help="onnxruntime threads per stream (default 1)")
    p.add_argument("--workers", type=int, help="inference threads (default 2)")
    p.add_argument("--max-queue", type=int, help="scans waiting over all streams before 503")
    p.add_argument("--max-pending-per-stream", type=int,
                   help="scans waiting on one stream before 429")
    p.add_argument("--max-streams", type=int, help="open streams at most (default 32)")
    p.add_argument("--stream-ttl-s", type=float, help="idle seconds before a stream closes")
    p.add_argument("--max-points", type=int, help="points per scan at most")
    p.add_argument("--max-streams-per-principal", type=int,
                   help="open streams of one principal at most (default 8)")
    p.add_argument("--max-body-bytes", type=int, help="push body size limit")
    p.add_argument("--max-request-body-bytes", type=int,
                   help="body size limit of every other route (default 64 KiB)")
    p.add_argument("--body-timeout-s", type=float,
                   help="seconds for a whole request body to arrive after its headers (408)")
    p.add_argument("--max-wait-s", type=float,
                   help="a scan that waited longer for inference is observed, not forecast "
                        "(status stale); a push may set its own max_wait_s")
    p.add_argument("--max-abs-timestamp-s", type=float, help="timestamps beyond +- are a 422")
    p.add_argument("--rewind-after", type=int,
                   help="scans in a row far behind the stream's clock that restart it (default 3)")
    p.add_argument("--max-connections", type=int,
                   help="open connections at most; past it the one waiting longest for a "
                        "request head is closed, else only health is answered (default 256)")
    p.add_argument("--header-timeout-s", type=float,
                   help="seconds for a whole request head to arrive (408; default 10)")
    p.add_argument("--keep-alive-timeout-s", type=int,
                   help="idle seconds before a keep-alive connection is closed (default 5)")
    p.add_argument("--allowed-origin", dest="allowed_origins", action="append",
                   metavar="SCHEME://HOST[:PORT]",
                   help="a web origin whose pages may call the API (CORS); repeat for several "
                        "(OGM_ALLOWED_ORIGINS, comma-separated); default none: requests with "
                        "any Origin are refused")
    p.add_argument("--frame-id", help="default sensor frame name in ROS headers")
    p.add_argument("--token-file", type=Path,
                   help="file of name:token lines (one principal each; a single line without a "
                        "colon is one token) guarding every non-health route; or OGM_TOKEN")
    p.add_argument("--log-level", choices=("critical", "error", "warning", "info", "debug"))
    p.add_argument("--keep-freed-memory", action=argparse.BooleanOptionalAction,
                   help="keep each request's large temporaries in the heap (malloc's mmap and "
                        "trim thresholds raised; default on)")
    p.add_argument("--malloc-arenas", type=int, metavar="N",
                   help="glibc malloc arenas at most (default 2; 0: glibc's default, or "
                        "MALLOC_ARENA_MAX from the environment)")
    return p


def settings_from(argv: Sequence[str] | None, environ: dict[str, str]) -> ServiceSettings:
    args = build_parser().parse_args(argv)
    settings = ServiceSettings.from_env(environ)
    flags = {k: v for k, v in vars(args).items()
             if v is not None and k not in ("model_dir", "token_file")}
    if args.model_dir:
        flags["models"] = tuple(ModelSource.parse(m) for m in args.model_dir)
    if args.token_file is not None:
        flags["principals"] = read_token_file(args.token_file)
    return ServiceSettings.from_dict({**settings.to_dict(), **flags})


def apply_allocator_settings(settings: ServiceSettings) -> str:
    """Make this process's malloc settings (ogm_infer.allocator) the ones ``settings`` asks for;
    what was applied, in words."""
    if not settings.keep_freed_memory:
        kept = "freed memory: glibc's thresholds"
    elif keep_freed_memory():
        kept = "freed memory kept (mmap and trim thresholds raised)"
    else:
        kept = "freed memory: not applied (no glibc mallopt)"
    if not settings.malloc_arenas:
        arenas = "malloc arenas: glibc's default"
        if os.environ.get("MALLOC_ARENA_MAX"):
            arenas += f" (MALLOC_ARENA_MAX={os.environ['MALLOC_ARENA_MAX']})"
    elif cap_malloc_arenas(settings.malloc_arenas):
        arenas = f"malloc arenas capped at {settings.malloc_arenas}"
    else:
        arenas = "malloc arenas: not capped (no glibc mallopt)"
    return f"{kept}; {arenas}"


def main(argv: Sequence[str] | None = None) -> int:
    try:
        settings = settings_from(argv, dict(os.environ))
    except SettingsError as e:
        print(f"ogm-serve: {e}", file=sys.stderr)
        return 2
    # Before the server's threads exist (uvicorn's loop, the pools, the backends'), since an arena
    # cap holds for arenas created after it.
    allocator = apply_allocator_settings(settings)
    import uvicorn

    from .app import create_app
    from .catalog import ModelCatalog
    from .connections import HEALTH_RESERVE, ConnectionLimits, guarded_h11
    from .guard import raise_fd_limit

    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log.info("settings %s", settings.redacted())
    log.info("allocator: %s", allocator)
    if not settings.principals:
        log.warning("no token: every route is open, and all clients share one principal")
    connections = raise_fd_limit(settings.max_connections, HEALTH_RESERVE)
    # Load the models before binding, so that a bad model directory is a clear message and exit
    # status 2 rather than a failed ASGI startup.
    catalog = ModelCatalog(settings)
    try:
        catalog.load()
    except (OSError, ValueError, BackendUnavailable) as e:
        print(f"ogm-serve: cannot load the model: {e}", file=sys.stderr)
        return 2
    log.info("%s", catalog.backend_summary())
    # One process: streams and their recurrent state live in memory, so uvicorn workers > 1
    # would split streams across processes.
    # Our h11 protocol (ogm_service.connections) keeps the header deadline and the connection
    # cap, and logs malformed requests once a minute at most; uvicorn's limit_concurrency stays off, since it counts idle connections and answers in
    # plain text.
    limits = ConnectionLimits(max_connections=connections,
                              header_timeout_s=settings.header_timeout_s)
    uvicorn.run(create_app(settings, catalog), host=settings.host, port=settings.port,
                http=guarded_h11(limits),
                log_level=settings.log_level, access_log=False, timeout_graceful_shutdown=5,
                timeout_keep_alive=settings.keep_alive_timeout_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
