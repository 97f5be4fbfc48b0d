"""The code, tests, benchmarks and docs describe the product, not the work log behind it."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCANNED = ("app", "tests", "bench", "docs")
SUFFIXES = {".py", ".md", ".js", ".html", ".css", ".toml", ".txt", ".json", ".yaml", ".yml"}

# An issue or round number, "(issue", "the issue's", the old development-notes folder.
LOG_WORDING = re.compile(
    r"\bissue[ -]?#?\d|\(issue\b|\bthe issue'?s?\b|\bround[ -]\d|docs/" + "notes",
    re.IGNORECASE,
)


def _files() -> list[Path]:
    found = [ROOT / "README.md"]
    for folder in SCANNED:
        found += [p for p in (ROOT / folder).rglob("*")
                  if p.is_file() and p.suffix in SUFFIXES and "__pycache__" not in p.parts
                  and p != Path(__file__).resolve()]
    return found


def test_no_issue_or_round_numbers_in_code_tests_benchmarks_or_docs() -> None:
    hits = []
    for path in _files():
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if LOG_WORDING.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert not hits, "development-log wording:\n" + "\n".join(hits)
