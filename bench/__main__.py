"""`python -m bench` (what `make bench` runs): every bench script here, one after another.

    python -m bench            # full runs; about 13 min on two cores, most of it
                               # bench_stream's 5-minute stream and bench_fleet's 4
    python -m bench --quick    # every script's --quick, about 1.5 min
    python -m bench --only bench_service bench_stream

Order: bench_henet, bench_detector, bench_service, bench_stream, bench_eval_modes,
bench_realtime (which reads bench_eval_modes' recall and MAE), bench_stages, bench_walk,
load, soak_streams, abuse, bench_fleet; a script not present is skipped with a note, one
that fails is reported and the rest still run (exit status 1 if any failed). Each prints its
own tables and writes bench/results/<name>.json. Scripts run one at a time so they never compete for
the cores.

Everything the scripts print is also written, per script, into ``docs/benchmarks.md`` (full
runs) or ``bench/results/benchmarks-quick.md`` (``--quick``), headed by the date and the
machine. A run with ``--only`` replaces the sections of the scripts it ran and keeps the
others as they were.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import importlib
import importlib.util
import io
import os
import platform
import re
import sys
import time
import traceback
from pathlib import Path
from typing import TextIO

SCRIPTS = ("bench_henet", "bench_detector", "bench_service", "bench_stream",
           "bench_eval_modes", "bench_realtime", "bench_stages", "bench_walk", "load",
           "soak_streams", "abuse", "bench_fleet")
REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "benchmarks.md"
QUICK_DOC = REPO / "bench" / "results" / "benchmarks-quick.md"
_SECTION = re.compile(r"<!-- bench: (\w+) -->\n(.*?)<!-- /bench -->\n", re.S)


class _Tee(io.TextIOBase):
    """Writes to the terminal and keeps a copy of what a script printed."""

    def __init__(self, terminal: TextIO) -> None:
        self.terminal = terminal
        self.copy = io.StringIO()

    def write(self, text: str) -> int:
        self.terminal.write(text)
        self.copy.write(text)
        return len(text)

    def flush(self) -> None:
        self.terminal.flush()


def machine(load: float | None = None) -> str:
    """One line naming the CPU, cores, memory, OS and the runtime versions; ``load``: the
    1-minute load average when the run began (default: now)."""
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = ""
    with contextlib.suppress(OSError, ValueError, IndexError):
        kib = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kib / 2**20:.0f} GiB memory"
    versions = [f"Python {platform.python_version()}"]
    for name in ("onnxruntime", "numpy", "cv2"):
        with contextlib.suppress(ImportError):
            versions.append(f"{name} {importlib.import_module(name).__version__}")
    with contextlib.suppress(OSError):
        load = os.getloadavg()[0] if load is None else load
    began = "" if load is None else f"; load average {load:.1f} when the run began"
    return (f"{cpu}, {os.cpu_count()} cores{mem}; {platform.system()} {platform.release()}; "
            + ", ".join(versions) + began)


def section(name: str, output: str, seconds: float, code: int) -> str:
    """The Markdown block of one script's run: its docstring's first line and its output."""
    module = sys.modules.get(f"bench.{name}")
    summary = ((module.__doc__ or "").strip().splitlines() or [""])[0] if module else ""
    status = "" if code == 0 else f", exit {code}"
    # Paths inside the checkout are shown relative to it: the page is read on any machine.
    body = output.replace(f"{REPO}/", "").rstrip() or "(no output)"
    return (f"<!-- bench: {name} -->\n## {name}\n\n{summary}\n\n"
            f"`python -m bench.{name}` ({seconds:.0f} s{status}):\n\n```\n{body}\n```\n"
            "<!-- /bench -->\n")


def write_doc(path: Path, sections: dict[str, str], command: str,
              load: float | None = None) -> None:
    """(Re)write the benchmark page: new sections replace old ones of the same script."""
    old = dict(_SECTION.findall(path.read_text())) if path.exists() else {}
    merged = {name: f"<!-- bench: {name} -->\n{text}<!-- /bench -->\n"
              for name, text in old.items()}
    merged.update(sections)
    now = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    head = ("# Benchmarks\n\n"
            "Written by `make bench` (`python -m bench`); never edited by hand. Each section is "
            "what one script printed in its last run.\n\n"
            f"- last run: {now}, `{command}`\n- machine: {machine(load)}\n\n")
    ordered = [merged[n] for n in SCRIPTS if n in merged]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(head + "\n".join(ordered))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="pass --quick to every script")
    parser.add_argument("--only", nargs="+", choices=SCRIPTS, metavar="NAME",
                        help=f"run only these, in the usual order ({', '.join(SCRIPTS)})")
    parser.add_argument("--doc", type=Path, default=None,
                        help="where to write the tables (default docs/benchmarks.md, or "
                             "bench/results/benchmarks-quick.md with --quick)")
    args = parser.parse_args(argv)
    load = os.getloadavg()[0]
    wanted = [s for s in SCRIPTS if args.only is None or s in args.only]
    failed: list[str] = []
    timings: list[tuple[str, str]] = []
    sections: dict[str, str] = {}
    for name in wanted:
        module_name = f"bench.{name}"
        if importlib.util.find_spec(module_name) is None:
            print(f"\n=== {name}: not present, skipped", flush=True)
            timings.append((name, "absent"))
            continue
        print(f"\n=== {name}{' --quick' if args.quick else ''}", flush=True)
        start = time.perf_counter()
        tee = _Tee(sys.stdout)
        with contextlib.redirect_stdout(tee):
            try:
                code = importlib.import_module(module_name).main(["--quick"] if args.quick else [])
            except Exception:
                traceback.print_exc(file=tee)
                code = 1
        elapsed = time.perf_counter() - start
        sections[name] = section(name, tee.copy.getvalue(), elapsed, code)
        timings.append((name, f"{elapsed:.0f} s" + ("" if code == 0 else f", exit {code}")))
        if code != 0:
            failed.append(name)
        sys.stdout.flush()
    print("\n=== bench summary")
    for name, what in timings:
        print(f"  {name:<16} {what}")
    doc = args.doc or (QUICK_DOC if args.quick else DOC)
    command = "python -m bench" + (" --quick" if args.quick else "") + (
        f" --only {' '.join(args.only)}" if args.only else "")
    write_doc(doc, sections, command, load)
    print(f"wrote {doc.relative_to(REPO) if doc.is_relative_to(REPO) else doc}")
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
