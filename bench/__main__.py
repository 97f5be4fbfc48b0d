"""`python -m bench` (what `make bench` runs): every bench script here, one after another.

    python -m bench            # full runs; about 8-9 min on the 2 shared cores, most of it
                               # bench_stream's 5-minute stream (issue 6 asks for 5 min)
    python -m bench --quick    # every script's --quick, about 1.5 min
    python -m bench --only bench_service bench_stream

Order: bench_henet, bench_detector, bench_service, bench_stream, bench_eval_modes,
bench_realtime (which reads bench_eval_modes' recall and MAE), bench_stages, load,
soak_streams, abuse; a script not present is skipped with a note, one that fails is
reported and the rest still run (exit status 1 if any failed). Each prints its own tables and writes
bench/results/<name>.json. Scripts run one at a time so they never compete for the cores.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import time
import traceback

SCRIPTS = ("bench_henet", "bench_detector", "bench_service", "bench_stream",
           "bench_eval_modes", "bench_realtime", "bench_stages", "load", "soak_streams", "abuse")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="pass --quick to every script")
    parser.add_argument("--only", nargs="+", choices=SCRIPTS, metavar="NAME",
                        help=f"run only these, in the usual order ({', '.join(SCRIPTS)})")
    args = parser.parse_args(argv)
    wanted = [s for s in SCRIPTS if args.only is None or s in args.only]
    failed: list[str] = []
    timings: list[tuple[str, str]] = []
    for name in wanted:
        module_name = f"bench.{name}"
        if importlib.util.find_spec(module_name) is None:
            print(f"\n=== {name}: not present, skipped", flush=True)
            timings.append((name, "absent"))
            continue
        print(f"\n=== {name}{' --quick' if args.quick else ''}", flush=True)
        start = time.perf_counter()
        try:
            code = importlib.import_module(module_name).main(["--quick"] if args.quick else [])
        except Exception:
            traceback.print_exc()
            code = 1
        elapsed = time.perf_counter() - start
        timings.append((name, f"{elapsed:.0f} s" + ("" if code == 0 else f", exit {code}")))
        if code != 0:
            failed.append(name)
        sys.stdout.flush()
    print("\n=== bench summary")
    for name, what in timings:
        print(f"  {name:<16} {what}")
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
