"""Photographs of everyday objects from GCompris's "categorization" activity (Debian's
``gcompris-qt-data``, main), for the small-object scenes of `app.evaluation.small_objects`.

The package keeps each activity's images inside a Qt resource file
(``usr/share/gcompris-qt/rcc/categorization.rcc``); `read_resources` reads that format
(a tree of names over zlib-compressed or stored blobs; a zstd-compressed one is refused).
`fetch` takes the photo it needs from the installed package when it is there, else
downloads it once (``apt-get download``, 44 MB, nothing installed), and keeps only it and
the activity's licence list (``README``) in ``HOME/var/gcompris-qt-data``.

The photo and its licence, as the package's README gives it (Wikimedia Commons):
``chair.webp``, a white wooden chair on a plain background, Pierre Gencey, public domain
(File:Gabriel_00.jpg; Debian's copyright file still lists the activity's earlier
``chair.jpg``, Dori, CC BY-SA 3.0: free either way).
"""

from __future__ import annotations

import shutil
import struct
import tempfile
import zlib
from collections.abc import Collection
from pathlib import Path

from app.evaluation import debian_data

PACKAGE = "gcompris-qt-data"
_RCC = Path("usr/share/gcompris-qt/rcc/categorization.rcc")
SYSTEM_RCC = Path("/") / _RCC
_FOLDER = "gcompris/src/activities/categorization/resource/images/others"
#: The photo `small_objects` cuts out, and the activity's list of sources and licences.
NEEDED = ("chair.webp", "README")

_DIRECTORY = 0x2
_ZLIB = 0x1
_ZSTD = 0x4


def cache_dir(home: Path) -> Path:
    """Where `fetch` keeps the photos: ``HOME/var/gcompris-qt-data``."""
    return debian_data.cache_dir(home, PACKAGE)


def find(home: Path) -> Path | None:
    """The folder holding the photos, if they were fetched."""
    folder = cache_dir(home)
    return folder if all((folder / name).is_file() for name in NEEDED) else None


def fetch(home: Path, *, timeout_s: float = 600.0) -> Path:
    """The photos' folder, taken from the installed package or a download of it once.

    Raises RuntimeError naming the step that failed (no apt-get, no network, a package that
    no longer holds the photos)."""
    found = find(home)
    if found is not None:
        return found
    target = cache_dir(home)
    with tempfile.TemporaryDirectory(prefix="mohe-gcompris-") as tmp:
        rcc = SYSTEM_RCC
        if not rcc.is_file():
            rcc = debian_data.unpack(PACKAGE, Path(tmp), timeout_s=timeout_s) / _RCC
        if not rcc.is_file():
            raise RuntimeError(f"{PACKAGE} has no {_RCC}")
        wanted = [f"{_FOLDER}/{name}" for name in NEEDED]
        files = read_resources(rcc.read_bytes(), wanted)
        missing = [name for name in wanted if name not in files]
        if missing:
            raise RuntimeError(f"{rcc} holds none of {', '.join(missing)}")
        staged = target.with_name(target.name + ".partial")
        shutil.rmtree(staged, ignore_errors=True)
        staged.mkdir(parents=True)
        for path, blob in files.items():
            (staged / Path(path).name).write_bytes(blob)
        debian_data.install_folder(staged, target)
    return target


def read_resources(data: bytes, wanted: Collection[str]) -> dict[str, bytes]:
    """The files named in ``wanted`` (paths inside the resource, no leading slash) of a Qt
    resource file's bytes, decompressed. Raises ValueError on a file that is not one."""
    if data[:4] != b"qres" or len(data) < 20:
        raise ValueError("not a Qt resource file (no 'qres' header)")
    version, tree, blobs, names = struct.unpack(">IIII", data[4:20])
    if version not in (1, 2, 3):
        raise ValueError(f"Qt resource format version {version} is not one this reads")
    node_size = 14 if version == 1 else 22
    want = set(wanted)
    out: dict[str, bytes] = {}

    def name_at(offset: int) -> str:
        (length,) = struct.unpack(">H", data[names + offset : names + offset + 2])
        start = names + offset + 6  # length, then a 4-byte hash, then UTF-16 text
        return data[start : start + 2 * length].decode("utf-16-be")

    pending = [(0, "")]
    while pending:
        index, prefix = pending.pop()
        at = tree + index * node_size
        name_offset, flags = struct.unpack(">IH", data[at : at + 6])
        path = f"{prefix}{name_at(name_offset)}" if index else ""
        if flags & _DIRECTORY:
            count, first = struct.unpack(">II", data[at + 6 : at + 14])
            pending += [(child, f"{path}/" if path else "") for child in
                        range(first, first + count)]
            continue
        if path not in want:
            continue
        (offset,) = struct.unpack(">I", data[at + 10 : at + 14])
        (size,) = struct.unpack(">I", data[blobs + offset : blobs + offset + 4])
        blob = data[blobs + offset + 4 : blobs + offset + 4 + size]
        if flags & _ZLIB:
            blob = zlib.decompress(blob[4:])  # qCompress: 4-byte length, then zlib
        elif flags & _ZSTD:
            raise ValueError(f"{path} is zstd-compressed, which this reader does not undo")
        out[path] = blob
    return out
