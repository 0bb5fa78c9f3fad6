"""BENCHMARKS.md is what ``tools/assemble_benchmarks.py`` makes of its sources
(``benchmarks/summary.md`` and ``benchmarks/results/*.md``): a hand edit of BENCHMARKS.md
that is not put back into them (``--split``) would be lost by the next assembly."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location(
        "assemble_benchmarks", ROOT / "tools" / "assemble_benchmarks.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_benchmarks_md_is_its_sources_assembled():
    assert _tool().main(["--check"]) == 0


def test_split_then_assemble_gives_the_same_file(tmp_path):
    tool = _tool()
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    text = (
        "# Benchmarks\n\nAssembled today.\n\n## Targets\n\n| a | b |\n\n"
        "<!-- benchmarks/results/zeta.md -->\n## Zeta\n\nz\n\n"
        "<!-- benchmarks/results/alpha.md -->\n## Alpha\n\na\n"
    )
    (tmp_path / "BENCHMARKS.md").write_text(text)
    assert tool.split(tmp_path) == ["summary", "zeta", "alpha"]
    assert (tmp_path / "benchmarks" / "summary.md").read_text() == "## Targets\n\n| a | b |\n"
    again = tool.assemble(tmp_path)
    assert "## Alpha\n\na" in again and "## Zeta\n\nz" in again
    assert again.index("Alpha") < again.index("Zeta")  # sources in the tool's order
