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
from pathlib import Path
from typing import Any

from app.camera.profile import CameraProfile
from app.core.files import write_text_atomic

#: The largest profile file or body read: a profile within the field caps is a few kB.
MAX_PROFILE_BYTES = 1024 * 1024


def load_profile(path: str | Path) -> CameraProfile:
    """Read and validate a profile file; its id is the file stem unless the file names one.
    A file over MAX_PROFILE_BYTES is refused (ValueError) without being read."""
    p = Path(path)
    with p.open("rb") as f:
        raw = f.read(MAX_PROFILE_BYTES + 1)
    if len(raw) > MAX_PROFILE_BYTES:
        raise ValueError(f"{p.name}: a profile file is at most {MAX_PROFILE_BYTES} bytes")
    data = json.loads(raw.decode("utf-8"))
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


#: Earlier versions of a profile kept by default: ``<name>.bak`` (the latest) to ``.bak.4``.
DEFAULT_HISTORY = 5


def history_paths(path: str | Path, keep: int = DEFAULT_HISTORY) -> list[Path]:
    """Where the earlier versions of ``path`` go, newest first: ``<name>.bak``, then
    ``<name>.bak.1`` … ``<name>.bak.{keep - 1}``."""
    p = Path(path)
    return [p.with_name(p.name + ".bak" + (f".{i}" if i else "")) for i in range(keep)]


def keep_version(
    path: str | Path, *, keep: int = DEFAULT_HISTORY, move: bool = False
) -> Path | None:
    """Keep the current file at ``path`` as its newest earlier version (``<name>.bak``),
    shifting the older ones down and dropping the oldest beyond ``keep``; with ``move`` the
    file itself goes (a removal), else it is copied. Returns the ``.bak`` path, or None
    when there was no file (or ``keep`` is 0: then a moved file is simply deleted)."""
    p = Path(path)
    if not p.exists():
        return None
    slots = history_paths(p, keep)
    if not slots:
        if move:
            p.unlink(missing_ok=True)
        return None
    # Versions beyond the history (left by a larger MOHE_PROFILE_HISTORY) go too.
    for extra in p.parent.glob(glob_escape(p.name) + ".bak.*"):
        suffix = extra.name[len(p.name) + 5:]
        if suffix.isdigit() and int(suffix) >= keep - 1:
            extra.unlink(missing_ok=True)
    for older, newer in zip(reversed(slots[1:]), reversed(slots[:-1]), strict=True):
        if newer.exists():
            os.replace(newer, older)
    try:
        if move:
            os.replace(p, slots[0])
        else:
            shutil.copy2(p, slots[0])
    except FileNotFoundError:
        return None  # removed meanwhile by someone outside the service
    return slots[0]


def glob_escape(name: str) -> str:
    """``name`` with glob's special characters taken literally."""
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def save_profile(
    profile: CameraProfile, path: str | Path, *, backup: bool = False,
    keep: int = DEFAULT_HISTORY,
) -> Path | None:
    """Write the canonical form to ``path`` atomically (creating its folder).

    The text goes to a temporary file in the same folder, is flushed to disk and renamed
    over ``path``, so a reader sees the old file or the new one, never half of one. With
    ``backup`` an existing file is kept as ``<name>.bak`` first, the ``keep`` latest earlier
    versions kept in all (`keep_version`); returns that path (or None).
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = profile_json(profile, p.stem)
    kept = keep_version(p, keep=keep) if backup else None
    # mkstemp makes the file private (0600); a profile keeps the mode it had, else 0644,
    # so a service running as another user can still read it.
    try:
        mode = p.stat().st_mode & 0o777
    except FileNotFoundError:
        mode = 0o644
    write_text_atomic(p, text, mode=mode)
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
