"""bench/planner.py's planner section: the compare run's numbers with the latency run's quoted
(what ``latency --doc`` writes again without running the comparison)."""

from __future__ import annotations

import json

from bench_support import ROOT, planner_bench


def test_the_planner_section_quotes_the_compare_run_and_the_latency_run(tmp_path):
    bench = planner_bench()
    compared = json.loads((ROOT / "bench/results/planner_compare.json").read_text())
    latency = json.loads((ROOT / "bench/results/planner_latency.json").read_text())
    text = bench.markdown(compared, latency)
    assert f"Written by `{compared['command']}`" in text
    entry = latency["service"]["entry_planner"]
    assert f"p99 {entry['p99_ms']:.1f} ms (target: p99 at most 1 s, met)" in text
    assert latency["created_at"] in text
    # Written into a document in place of the old section, the rest kept.
    doc = tmp_path / "results.md"
    doc.write_text(f"# head\n\n{bench.markdown(compared, None)}\n# tail\n", encoding="utf-8")
    bench.write_section(doc, text)
    written = doc.read_text(encoding="utf-8")
    assert written.startswith("# head") and written.rstrip().endswith("# tail")
    assert written.count("<!-- begin planner -->") == 1 and latency["created_at"] in written
