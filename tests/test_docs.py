"""The docs say what the code does."""
from pathlib import Path

from ood_suite import catalog, docs

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_md_catalog_tables_match_the_catalog():
    text = (ROOT / "BENCHMARK.md").read_text()
    assert docs.render(text) == text, "BENCHMARK.md is stale: run `python -m ood_suite.docs`"


def test_every_id_and_variant_is_in_benchmark_md():
    text = (ROOT / "BENCHMARK.md").read_text()
    for name in (*catalog.TASKS, *catalog.VARIANTS):
        assert f"| {name} |" in text
    assert f"{len(catalog.ENTRIES)} in all" in text


def test_docs_check_can_fail():
    committed = (ROOT / "BENCHMARK.md").read_text()
    for old, new in (("| id 2 |", "| id 3 |"), ("| [0.1, 3.0] |", "| [0.1, 4.0] |")):
        assert old in committed
        text = committed.replace(old, new, 1)
        assert docs.render(text) != text
