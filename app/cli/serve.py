"""`mohe serve`: run the service under uvicorn."""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("serve", help="run the HTTP/WebSocket service (settings from MOHE_*)")
    p.add_argument("--host", help="bind address (MOHE_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (MOHE_PORT, default 8000)")
    p.add_argument("--calibrations", help="profiles folder (MOHE_CALIBRATIONS)")
    p.add_argument("--model", help="ONNX model path (MOHE_MODEL)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from app.core.config import Settings
    from app.core.errors import validation_detail
    from app.core.memory import limit_arenas

    flags: dict[str, Any] = {
        name: value for name in ("host", "port", "calibrations", "model")
        if (value := getattr(args, name)) is not None
    }
    try:
        # Flags win over MOHE_* variables: init values take precedence in pydantic-settings.
        settings = Settings(**flags)
    except ValidationError as exc:
        print(f"mohe: invalid settings: {validation_detail(exc)}", file=sys.stderr)
        return 2
    if settings.malloc_trim:
        # Fewer glibc arenas keep less freed memory per decode thread; capped before any
        # thread starts (the model runtime's), since an arena once made is kept for ever.
        limit_arenas(2)

    import uvicorn

    from app.api.app import build_service, create_app
    from app.server.protocols import raise_file_limit, uvicorn_config

    logging.basicConfig(
        level=settings.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s %(message)s",
    )
    from app.api.fleet import fleet_settings

    settings = fleet_settings(settings)  # a fleet replica reads a mirror of the Redis store
    try:
        service = build_service(settings)
    except Exception as exc:  # every startup failure: one line and a non-zero exit
        print(f"mohe: cannot start: {exc}", file=sys.stderr)
        return 2
    try:
        app = create_app(settings, service=service)
        raise_file_limit()  # every connection is a file: the soft limit is often 1024
        server = uvicorn.Server(uvicorn_config(app, settings))
        server.run()
    except KeyboardInterrupt:
        return 0
    # uvicorn returns after a failed startup with started == False: exit non-zero.
    return 0 if server.started else 3
