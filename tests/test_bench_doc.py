"""`make bench` writes docs/benchmarks.md: the date, the machine, one section per script."""

from __future__ import annotations

from pathlib import Path

from bench.__main__ import machine, section, write_doc


def test_a_partial_run_replaces_only_its_own_sections(tmp_path: Path) -> None:
    doc = tmp_path / "benchmarks.md"
    write_doc(doc, {"bench_henet": section("bench_henet", "table A", 1.0, 0),
                    "load": section("load", "table B", 2.0, 0)}, "python -m bench")
    write_doc(doc, {"load": section("load", "table C", 3.0, 1)}, "python -m bench --only load")
    text = doc.read_text()
    assert "table A" in text and "table C" in text and "table B" not in text
    assert text.index("## bench_henet") < text.index("## load")
    assert "exit 1" in text
    assert "`python -m bench --only load`" in text


def test_the_page_names_the_machine_it_ran_on() -> None:
    line = machine()
    assert "cores" in line and "Python 3." in line and "onnxruntime" in line


def test_the_header_gives_the_load_when_the_run_began_not_when_it_ended(tmp_path: Path) -> None:
    doc = tmp_path / "benchmarks.md"
    write_doc(doc, {"load": section("load", "table", 1.0, 0)}, "python -m bench", load=37.25)
    assert "load average 37.2 when the run began" in doc.read_text()
