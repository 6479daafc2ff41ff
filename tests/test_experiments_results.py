"""Result folders are atomic: a failed or killed write never leaves a half result."""

import json

import pytest

from common.errors import ResultsExistError
from experiments.results import ResultFolder, to_csv, to_markdown

ROWS = [
    {
        "method": "topk",
        "ensemble": "4x_mixed",
        "k": 1,
        "minADE": 2.0,
        "minFDE": 4.0,
        "MR": 0.5,
        "offroad": None,
        "true_minADE": None,
        "true_minFDE": None,
    },
    {
        "method": "topk",
        "ensemble": "4x_mixed",
        "k": 5,
        "minADE": 1.0,
        "minFDE": 2.0,
        "MR": 0.25,
        "offroad": None,
        "true_minADE": None,
        "true_minFDE": None,
        "q_risk": 1.5,
    },
]


def _results(tag):
    return {"name": "r", "config": {"tag": tag}, "members": [], "rows": ROWS}


def _boom(folder):
    raise RuntimeError("killed while drawing")


def test_failed_write_leaves_nothing_and_keeps_the_old_result(tmp_path):
    folder = ResultFolder(tmp_path, "r")
    with pytest.raises(RuntimeError):
        folder.write(_results("first"), figures=_boom)
    assert list(tmp_path.iterdir()) == []
    folder.write(_results("first"))
    forced = ResultFolder(tmp_path, "r", force=True)
    with pytest.raises(RuntimeError):
        forced.write(_results("second"), figures=_boom)
    assert json.loads((tmp_path / "r" / "results.json").read_text())["config"]["tag"] == "first"
    forced.write(_results("second"))
    assert json.loads((tmp_path / "r" / "results.json").read_text())["config"]["tag"] == "second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


def test_stale_temp_folder_of_a_killed_run_is_removed_not_read(tmp_path):
    stale = tmp_path / ".r.tmp-dead"
    stale.mkdir()
    (stale / "results.json").write_text("{truncated")
    ResultFolder(tmp_path, "r").write(_results("fresh"))
    assert not stale.exists()
    assert json.loads((tmp_path / "r" / "results.json").read_text())["config"]["tag"] == "fresh"
    with pytest.raises(ResultsExistError, match="force=true"):
        ResultFolder(tmp_path, "r").check()


def test_tables_show_every_metric_with_a_value():
    table = to_markdown(ROWS)
    header = table.splitlines()[0]
    assert "minADE_1" in header and "MR_5" in header and "offroad" not in header
    assert "| 4x_mixed | topk | 2.000 | 1.000 |" in table
    lines = to_csv(ROWS).splitlines()
    assert lines[0].startswith("method,ensemble,k,minADE") and lines[0].endswith("q_risk")
    assert len(lines) == 3


def test_member_report_is_written_atomically(tmp_path):
    from experiments import member_report
    from tests.fixtures.ensemble import fabricate_world

    fabricate_world(tmp_path, agents=5, seeds=2, splits=("val",))
    report = member_report.build_report(tmp_path, "val")
    assert set(report["families"]) == {"lapred", "laformer", "pgp"}
    assert {p["pair"] for p in report["diversity"]} >= {"lapred / pgp", "pgp / pgp (other seed)"}
    out = member_report.write(tmp_path, report)
    first = (out / "table.md").read_text()
    assert "| lapred | 2 |" in first
    member_report.write(tmp_path, report)  # replaces the folder, leaves no temp folders
    assert sorted(p.name for p in out.parent.iterdir()) == ["members"]
