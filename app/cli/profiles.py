"""`mohe profiles export DIR` and `mohe profiles import DIR`: back up and restore the fleet's
profile store (Redis, ``MOHE_REDIS_URL``) as one ``ID.json`` file per camera.

An import checks every file first and changes nothing when one does not validate; it is
one change of the store, which every replica applies within a second or two.
"""

from __future__ import annotations

import argparse
import asyncio
import re
import sys
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

#: A camera id is a file stem: the same rule as the API's (PUT /cameras/{id}).
_CAMERA_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `profiles export` and `profiles import`."""
    parser = subparsers.add_parser(
        "profiles", help="back up or restore the fleet's profiles in Redis (MOHE_REDIS_URL)")
    sub = parser.add_subparsers(dest="profiles_command", required=True, metavar="ACTION")
    for name, text in (("export", "write every profile to DIR/ID.json"),
                       ("import", "load DIR/*.json into the store (one change)")):
        p = sub.add_parser(name, help=text)
        p.add_argument("dir", type=Path, metavar="DIR")
        p.add_argument("--redis", default=None, metavar="URL",
                       help="redis://host:port/db (default: MOHE_REDIS_URL)")
        if name == "import":
            p.add_argument("--replace", action="store_true",
                           help="also remove the profiles that are not in DIR")
        p.set_defaults(func=_export if name == "export" else _import)


def _url(args: argparse.Namespace) -> str | None:
    if args.redis:
        return str(args.redis)
    from pydantic import ValidationError

    from app.core.config import Settings
    from app.core.errors import validation_detail

    try:
        url = Settings().redis_url
    except ValidationError as exc:
        print(f"mohe: invalid settings: {validation_detail(exc)}", file=sys.stderr)
        return None
    if not url:
        print("mohe profiles: no store: set MOHE_REDIS_URL (or pass --redis URL)",
              file=sys.stderr)
    return url


def check_folder(folder: Path) -> list[str]:
    """Why each ``*.json`` of ``folder`` cannot be imported (empty: all can)."""
    from app.camera.store import load_profile

    problems = []
    for path in sorted(folder.glob("*.json")):
        if not _CAMERA_ID.match(path.stem):
            problems.append(f"{path.name}: {path.stem!r} is not a camera id "
                            "(letters, digits, '_', '.', '-'; 64 at most)")
            continue
        try:
            load_profile(path).geometry()
        except Exception as exc:
            problems.append(f"{path.name}: {exc}")
    return problems


def _export(args: argparse.Namespace) -> int:
    url = _url(args)
    if url is None:
        return 2

    async def run() -> int:
        from app.fleet.client import connect
        from app.fleet.store import ProfileStore

        client = connect(url)
        try:
            written = await ProfileStore(client).export_dir(args.dir)
        finally:
            await client.aclose()
        print(f"exported {len(written)} profile(s) to {args.dir}")
        return 0

    return _redis_run(run)


def _import(args: argparse.Namespace) -> int:
    url = _url(args)
    if url is None:
        return 2
    folder: Path = args.dir
    if not folder.is_dir():
        print(f"mohe profiles: no such folder: {folder}", file=sys.stderr)
        return 2
    problems = check_folder(folder)
    if problems:
        print("mohe profiles: nothing imported; fix these first:\n  " + "\n  ".join(problems),
              file=sys.stderr)
        return 2

    async def run() -> int:
        from app.fleet.client import connect
        from app.fleet.store import ProfileStore

        client = connect(url)
        try:
            store = ProfileStore(client)
            revision = await store.import_dir(folder, replace=args.replace)
            count = len(await store.ids())
        finally:
            await client.aclose()
        print(f"imported {len(list(folder.glob('*.json')))} profile(s) from {folder}; "
              f"the store has {count} (revision {revision})")
        return 0

    return _redis_run(run)


def _redis_run(run: Callable[[], Coroutine[Any, Any, int]]) -> int:
    from app.fleet.client import REDIS_DOWN

    try:
        code: int = asyncio.run(run())
    except REDIS_DOWN as exc:
        print(f"mohe profiles: Redis is unreachable: {exc}", file=sys.stderr)
        return 1
    return code
