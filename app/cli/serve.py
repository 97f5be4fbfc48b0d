"""`mohe serve`: run the service under uvicorn."""

from __future__ import annotations

import argparse
import logging
import os
import sys


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("serve", help="run the HTTP/WebSocket service (settings from MOHE_*)")
    p.add_argument("--host", help="bind address (MOHE_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (MOHE_PORT, default 8000)")
    p.add_argument("--calibrations", help="profiles folder (MOHE_CALIBRATIONS)")
    p.add_argument("--model", help="ONNX model path (MOHE_MODEL)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for flag, env in (("host", "MOHE_HOST"), ("port", "MOHE_PORT"),
                      ("calibrations", "MOHE_CALIBRATIONS"), ("model", "MOHE_MODEL")):
        value = getattr(args, flag)
        if value is not None:
            os.environ[env] = str(value)

    import uvicorn
    from pydantic import ValidationError

    from app.api.app import build_state, create_app, load_detector
    from app.core.config import Settings

    try:
        settings = Settings()
    except ValidationError as exc:
        print(f"mohe: invalid settings:\n{exc}", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=settings.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s %(message)s",
    )
    try:
        state = build_state(settings, load_detector)
    except Exception as exc:  # every startup failure: one line and a non-zero exit
        print(f"mohe: cannot start: {exc}", file=sys.stderr)
        return 2
    try:
        app = create_app(settings, state=state)
        config = uvicorn.Config(
            app, host=settings.host, port=settings.port, log_level=settings.log_level,
            access_log=False, ws_max_size=int(settings.stream_max_message_mb * 1024 * 1024),
            lifespan="on",
        )
        server = uvicorn.Server(config)
        server.run()
    except KeyboardInterrupt:
        return 0
    # uvicorn returns after a failed startup with started == False: exit non-zero.
    return 0 if server.started else 3
