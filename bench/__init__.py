"""Benchmark scripts: `python -m bench` runs them all, `python -m bench.<name>` one."""
