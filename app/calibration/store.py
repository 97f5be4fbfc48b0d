"""Camera profile files: reading, the canonical JSON form, and atomic writes.

Files are written in one canonical form so that loading and saving gives the same bytes:
the model's field order, two-space indentation, lists and objects of plain values on one
line, floats as Python's shortest round-trip repr, absent (None) fields left out, the
``id`` left out when it equals the file's stem, and a final newline.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from app.geometry.profile import CameraProfile


def load_profile(path: str | Path) -> CameraProfile:
    """Read and validate a profile file; its id is the file stem unless the file names one."""
    p = Path(path)
    data = json.loads(p.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise ValueError(f"{p}: a camera profile must be a JSON object")
    data.setdefault("id", p.stem)
    return CameraProfile.model_validate(data)


def profile_json(profile: CameraProfile, stem: str | None = None) -> str:
    """The canonical file text (``id`` omitted when it equals ``stem``)."""
    data = profile.model_dump(mode="json", exclude_none=True)
    if not profile.id or profile.id == stem:
        data.pop("id")
    return _format(data, 0) + "\n"


def save_profile(profile: CameraProfile, path: str | Path, *, backup: bool = False) -> Path | None:
    """Write the canonical form to ``path`` atomically (creating its folder).

    The text goes to a temporary file in the same folder, is flushed to disk and renamed
    over ``path``, so a reader sees the old file or the new one, never half of one. With
    ``backup`` an existing file is kept as ``<name>.bak`` first; returns that path (or None).
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = profile_json(profile, p.stem)
    kept: Path | None = None
    if backup and p.exists():
        kept = p.with_name(p.name + ".bak")
        shutil.copy2(p, kept)
    # mkstemp makes the file private (0600); a profile keeps the mode it had, else 0644,
    # so a service running as another user can still read it.
    mode = p.stat().st_mode & 0o777 if p.exists() else 0o644
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            out.write(text)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return kept


def _format(value: Any, level: int) -> str:
    """JSON with containers of plain values on one line, nested ones indented by two."""
    if isinstance(value, dict):
        items = [(json.dumps(k), v) for k, v in value.items()]
        if all(_plain(v) for _, v in items):
            return "{" + ", ".join(f"{k}: {_format(v, 0)}" for k, v in items) + "}"
        pad = "  " * (level + 1)
        body = ",\n".join(f"{pad}{k}: {_format(v, level + 1)}" for k, v in items)
        return "{\n" + body + "\n" + "  " * level + "}"
    if isinstance(value, list):
        if all(_plain(v) for v in value):
            return "[" + ", ".join(_format(v, 0) for v in value) + "]"
        pad = "  " * (level + 1)
        body = ",\n".join(pad + _format(v, level + 1) for v in value)
        return "[\n" + body + "\n" + "  " * level + "]"
    return json.dumps(value, ensure_ascii=False, allow_nan=False)


def _plain(value: Any) -> bool:
    """A scalar or an empty container: written inline inside its parent."""
    return not isinstance(value, dict | list) or not value
