"""The result blocks of README.md and docs/results.md are the markdown of the committed
docs/results/*.json (tools/readme.py), or a view of it, and that markdown is what its
experiment or report makes of the file's own rows and findings: a hand edit anywhere, or a
stale result file, fails here."""

from __future__ import annotations

import json
import re

import pytest

import demo
from bench import fresh_clone
from common.errors import UsageError
from data.synthetic import stats
from experiments import diversity, learning_curve, member_report
from experiments.registry import experiment
from tools.readme import BLOCK, DOCUMENTS, README, REPO, RESULTS, blocks, collect, render, strip

REPORTS = {  # result files that are not evaluate.py experiments -> their markdown
    "demo_timings": demo.markdown,
    "world_stats": stats.markdown,
    "members": member_report.markdown,
    "diversity": diversity.markdown,
    "fresh_clone": fresh_clone.markdown,
    **{
        f"learning_curve-{model}": learning_curve.markdown
        for model in ("lapred", "pgp", "laformer")
    },
}
BLOCKS = [(doc, m.group(2)) for doc in DOCUMENTS for m in BLOCK.finditer(doc.read_text())]


def bodies(text: str) -> dict[str, str]:
    return {m.group(2): m.group(5) for m in BLOCK.finditer(text)}


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda d: d.name)
def test_document_blocks_equal_their_render_from_docs_results(doc):
    text = doc.read_text()
    assert render(text) == text, f"{doc.name} is stale: run python -m tools.readme"


def test_every_result_file_is_a_block_of_a_document():
    names = {name for _, name in BLOCKS}
    assert sorted(names) == sorted(p.stem for p in RESULTS.glob("*.json"))
    assert len(blocks("\n".join(doc.read_text() for doc in DOCUMENTS))) == len(names)


def test_the_readme_is_short_and_links_the_design_and_the_guide():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    for target in ("docs/design.md", "CONTRIBUTING.md", "docs/results.md"):
        assert f"]({target})" in text and (REPO / target).is_file()


@pytest.mark.parametrize("path", sorted(RESULTS.glob("*.json")), ids=lambda p: p.stem)
def test_a_result_files_markdown_is_what_its_maker_makes_of_its_rows(path):
    results = json.loads(path.read_text())
    if "experiment" in results:
        module = experiment(results["experiment"])
        assert results["findings"] == json.loads(json.dumps(module.findings(results)))
        make = module.markdown
    else:
        make = REPORTS[results["name"]]
    assert results["markdown"] == make(results)


@pytest.mark.parametrize(("doc", "name"), BLOCKS, ids=lambda v: getattr(v, "name", v))
def test_a_hand_edited_number_in_a_block_fails(doc, name):
    text = doc.read_text()
    body = bodies(text)[name]
    number = re.search(r"\d+\.\d{3}", body) or re.search(r"\d+ s\b", body)
    assert number is not None, f"block {name} of {doc.name} shows no number"
    digit = number.start() if number.group().endswith(" s") else number.end() - 1
    wrong = str((int(body[digit]) + 1) % 10)
    edited = text.replace(body, body[:digit] + wrong + body[digit + 1 :], 1)
    assert edited != text
    assert render(edited) == text  # the render puts the committed number back


def test_a_view_keeps_the_named_columns_rows_and_bullets(tmp_path):
    markdown = (
        "Intro line.\n\n| who | a | b |\n|---|---:|---|\n| x | 1.000 | 2 |\n| y | 3.000 | 4 |\n"
    )
    markdown += "\n| other |\n|---|\n| z |\n\n- Lowest a: x 1.000.\n- Highest a: y 3.000.\n"
    (tmp_path / "one.json").write_text(json.dumps({"markdown": markdown}))
    text = "<!-- results:one from results/one columns=a,who rows=y lines=Lowest -->\n"
    text += "<!-- /results:one -->\n"
    body = bodies(render(text, tmp_path))["one"]
    assert body == "| a | who |\n|---:|---|\n| 3.000 | y |\n\n- Lowest a: x 1.000.\n"
    whole = bodies(render(text.replace(" columns=a,who rows=y lines=Lowest", ""), tmp_path))
    assert whole["one"] == markdown  # no options: the whole markdown
    with pytest.raises(UsageError, match="unknown option colums="):
        render(text.replace("columns", "colums"), tmp_path)
    with pytest.raises(UsageError, match="columns=a,c keeps nothing"):
        render(text.replace("columns=a,who", "columns=a,c"), tmp_path)  # a renamed column
    with pytest.raises(UsageError, match="lines=Best keeps nothing"):
        render(text.replace("lines=Lowest", "lines=Best"), tmp_path)


def test_a_block_name_with_two_sources_is_refused():
    text = "<!-- results:one from results/a -->\n<!-- /results:one -->\n"
    with pytest.raises(UsageError, match="results:one comes from both results/a and results/b"):
        blocks(text + text.replace("results/a", "results/b"))


def test_collect_copies_each_blocks_source_without_config(tmp_path):
    root, out = tmp_path / "root", tmp_path / "results"
    folder = root / "results" / "one"
    folder.mkdir(parents=True)
    run = {"markdown": "| a |\n|---|\n| 1 |", "config": {"x": 1}, "members": [{"path": "p"}]}
    (folder / "results.json").write_text(json.dumps(run))
    text = "<!-- results:one from results/one -->\nold\n<!-- /results:one -->\n"
    text += "<!-- results:two from results/two -->\nkept\n<!-- /results:two -->\n"
    assert collect(root, text, out) == [out / "one.json"]  # two's source is missing: kept
    assert json.loads((out / "one.json").read_text()) == strip(run)
    assert "config" not in strip(run) and strip(run)["member_count"] == 1
    assert render(text.split("<!-- results:two")[0], out).splitlines()[1] == "| a |"
