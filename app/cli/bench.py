"""`mohe bench`: the benchmark suite of a source checkout (what `make bench` runs)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bench", help="run the benchmark suite (bench/ of a source checkout)")
    p.add_argument("--quick", action="store_true", help="few iterations, for a smoke run")
    p.add_argument("--only", nargs="+", metavar="NAME",
                   help="run only these scripts, e.g. bench_henet bench_service")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not (Path.cwd() / "bench" / "__main__.py").is_file():
        print("mohe bench: run it from the root of a mohe source checkout (bench/ is not "
              "installed with the package)", file=sys.stderr)
        return 2
    command = [sys.executable, "-m", "bench"]
    if args.quick:
        command.append("--quick")
    if args.only:
        command += ["--only", *args.only]
    return subprocess.call(command)
