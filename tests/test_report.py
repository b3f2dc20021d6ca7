"""benchmarks/report.py: the provenance and the Markdown every benchmark prints and appends."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
import report  # noqa: E402


def test_markdown_table_aligns_columns_named_with_a_colon_right():
    table = report.markdown_table(["what", "median ms:"], [["rolling_step", "0.412"], ["encode", 9]])
    assert table == (
        "| what | median ms |\n"
        "| --- | ---: |\n"
        "| rolling_step | 0.412 |\n"
        "| encode | 9 |\n"
    )


def test_markdown_table_names_a_row_with_the_wrong_number_of_cells():
    with pytest.raises(ValueError, match=r"\['rolling_step'\]: 1 cells for 2 columns \['what', 'median ms'\]"):
        report.markdown_table(["what", "median ms:"], [["rolling_step"]])


def test_commit_prefers_ravel_commit_then_git(monkeypatch):
    monkeypatch.setenv("RAVEL_COMMIT", "abc1234")
    assert report.commit() == "abc1234"
    monkeypatch.delenv("RAVEL_COMMIT")
    git = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=BENCHMARKS
    )
    expected = git.stdout.strip() if git.returncode == 0 else "unknown"
    assert report.commit() == expected


def test_provenance_names_card_date_commit_and_jax(monkeypatch):
    import datetime

    import jax

    monkeypatch.setenv("RAVEL_COMMIT", "abc1234")
    assert report.provenance(card="NVIDIA H100 80GB HBM3") == (
        f"NVIDIA H100 80GB HBM3, {datetime.date.today().isoformat()}, commit abc1234, jax {jax.__version__}"
    )


def test_publish_prints_and_appends_without_truncating(tmp_path, capsys):
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n")
    table = report.markdown_table(["a:"], [[1]])
    section = report.publish("First", "On a card.", table, results)
    report.publish("Second", "Again.", [table, table], results)
    assert section == "\n### First\n\nOn a card.\n\n| a |\n| ---: |\n| 1 |\n"
    text = results.read_text()
    assert text.startswith("# Results\n" + section)
    assert text.endswith("\n### Second\n\nAgain.\n\n| a |\n| ---: |\n| 1 |\n\n| a |\n| ---: |\n| 1 |\n")
    assert capsys.readouterr().out.count("### ") == 2


def test_publish_without_a_results_file_writes_nothing(tmp_path, capsys):
    report.publish("Only printed", "Here.", report.markdown_table(["a"], [["x"]]), None)
    assert "### Only printed" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []
