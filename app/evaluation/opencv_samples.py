"""OpenCV's sample data (``samples/data``: vtest.avi, messi5.jpg, ...) from Debian's
``opencv-doc`` package, for `app.evaluation.people_pixels`.

Looked for where the package installs it (``/usr/share/doc/opencv-doc/examples/data``),
else in ``HOME/var/opencv-doc`` (MOHE_HOME), where `fetch` puts it: ``apt-get download
opencv-doc`` (96 MB, the registry the workplace reaches) and ``dpkg -x`` into a temporary
folder, keeping only the data folder (about 40 MB). Nothing is installed into the system.
Licence: OpenCV's, Apache-2.0 and BSD-3-Clause (Debian's copyright file for the package);
the files stay outside the repository.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

PACKAGE = "opencv-doc"
#: Where the package puts the data, relative to the root it is unpacked into.
_MEMBER = Path("usr/share/doc/opencv-doc/examples/data")
SYSTEM_DIR = Path("/") / _MEMBER
#: What `people_pixels` reads; a folder holding these counts as the samples.
NEEDED = ("vtest.avi", "messi5.jpg")


def cache_dir(home: Path) -> Path:
    """Where `fetch` keeps the data: ``HOME/var/opencv-doc``."""
    return home / "var" / PACKAGE


def find(home: Path) -> Path | None:
    """The samples folder if it is on this machine (installed package, or fetched)."""
    for folder in (SYSTEM_DIR, cache_dir(home)):
        if all((folder / name).is_file() for name in NEEDED):
            return folder
    return None


def fetch(home: Path, *, timeout_s: float = 600.0) -> Path:
    """The samples folder, downloading the Debian package once if it is not here.

    Raises RuntimeError naming the step that failed (no apt-get or dpkg, no network, ...)."""
    found = find(home)
    if found is not None:
        return found
    if shutil.which("apt-get") is None or shutil.which("dpkg") is None:
        raise RuntimeError(f"OpenCV samples need Debian's {PACKAGE} package: no apt-get/dpkg")
    target = cache_dir(home)
    with tempfile.TemporaryDirectory(prefix="mohe-opencv-doc-") as tmp:
        work = Path(tmp)
        step = _download(work, timeout_s)
        if not sorted(work.glob(f"{PACKAGE}_*.deb")):
            # A fresh machine may have no package lists yet: read them once, then retry.
            subprocess.run(["apt-get", "update"], capture_output=True, timeout=timeout_s,
                           check=False)
            step = _download(work, timeout_s)
        debs = sorted(work.glob(f"{PACKAGE}_*.deb"))
        if not debs:
            raise RuntimeError(f"apt-get download {PACKAGE} failed: "
                               f"{(step.stderr or step.stdout).strip()[-300:]}")
        tree = work / "tree"
        subprocess.run(["dpkg", "-x", str(debs[0]), str(tree)], check=True, timeout=timeout_s,
                       capture_output=True)
        staged = target.with_name(target.name + ".partial")
        shutil.rmtree(staged, ignore_errors=True)
        staged.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(tree / _MEMBER, staged)
        shutil.rmtree(target, ignore_errors=True)
        staged.rename(target)
    found = find(home)
    if found is None:
        raise RuntimeError(f"{PACKAGE} has no {', '.join(NEEDED)} under {_MEMBER}")
    return found


def _download(folder: Path, timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["apt-get", "download", PACKAGE], cwd=folder, capture_output=True,
                          text=True, timeout=timeout_s, check=False)
