"""OpenCV's sample data (``samples/data``: vtest.avi, messi5.jpg, ...) from Debian's
``opencv-doc`` package, for `app.evaluation.people_pixels` and `small_objects`, with the
photographs of OpenCV's documentation those need (``DOC_IMAGES``: a Kinect frame of the
surface-matching tutorial with a bottle standing on a table).

Looked for where the package installs it (``/usr/share/doc/opencv-doc/examples/data``),
else in ``HOME/var/opencv-doc`` (MOHE_HOME), where `fetch` puts it: ``apt-get download
opencv-doc`` (96 MB, the registry the workplace reaches) and ``dpkg -x`` into a temporary
folder, keeping only the data folder (about 40 MB) and DOC_IMAGES. Nothing is installed into
the system. Licence: OpenCV's, Apache-2.0 and BSD-3-Clause (Debian's copyright file for the
package); the files stay outside the repository.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from app.evaluation import debian_data

PACKAGE = "opencv-doc"
#: Where the package puts the data, relative to the root it is unpacked into.
_MEMBER = Path("usr/share/doc/opencv-doc/examples/data")
SYSTEM_DIR = Path("/") / _MEMBER
#: Where the package puts the documentation's pictures.
_DOC_MEMBER = Path("usr/share/doc/opencv-doc/opencv4/html")
#: The documentation's photographs kept beside the data.
DOC_IMAGES = ("gsoc_forg_matches.jpg",)
#: What `people_pixels` and `small_objects` read; a folder holding these counts as the samples.
NEEDED = ("vtest.avi", "messi5.jpg", *DOC_IMAGES)


def cache_dir(home: Path) -> Path:
    """Where `fetch` keeps the data: ``HOME/var/opencv-doc``."""
    return debian_data.cache_dir(home, PACKAGE)


def find(home: Path) -> Path | None:
    """The samples folder if it is on this machine (installed package, or fetched)."""
    for folder in (SYSTEM_DIR, cache_dir(home)):
        if all((folder / name).is_file() for name in NEEDED):
            return folder
    return None


def fetch(home: Path, *, timeout_s: float = 600.0) -> Path:
    """The samples folder, downloading the Debian package once if it is not here (or only
    the files a fetched folder lacks, copied in one by one).

    Raises RuntimeError naming the step that failed (no apt-get or dpkg, no network, ...)."""
    found = find(home)
    if found is not None:
        return found
    target = cache_dir(home)
    with tempfile.TemporaryDirectory(prefix="mohe-opencv-doc-") as tmp:
        installed = SYSTEM_DIR.is_dir() and all(
            (Path("/") / _DOC_MEMBER / name).is_file() for name in DOC_IMAGES)
        root = Path("/") if installed else debian_data.unpack(PACKAGE, Path(tmp),
                                                              timeout_s=timeout_s)
        sources = {name: root / _DOC_MEMBER / name for name in DOC_IMAGES}
        missing = [str(p) for p in (root / _MEMBER, *sources.values()) if not p.exists()]
        if missing:
            raise RuntimeError(f"{PACKAGE} has no {', '.join(missing)}")
        if target.is_dir():  # a folder fetched before: add what it lacks, file by file
            for name in NEEDED:
                if not (target / name).is_file():
                    part = target / f"{name}.partial"
                    shutil.copyfile(sources.get(name, root / _MEMBER / name), part)
                    part.rename(target / name)
        else:
            staged = target.with_name(target.name + ".partial")
            shutil.rmtree(staged, ignore_errors=True)
            staged.parent.mkdir(parents=True, exist_ok=True)
            shutil.copytree(root / _MEMBER, staged)
            for name, source in sources.items():
                shutil.copyfile(source, staged / name)
            debian_data.install_folder(staged, target)
    found = find(home)
    if found is None:
        raise RuntimeError(f"{PACKAGE} has no {', '.join(NEEDED)} under {_MEMBER}")
    return found
