"""The result blocks of README.md and docs/results.md, filled from the small result files
committed under docs/results/.

    python -m tools.readme --collect artifacts   # copy the runs' results into docs/results/, render
    python -m tools.readme                       # render both documents from docs/results/
    python -m tools.readme --check               # exit 1 when a document differs from the render

A block is ``<!-- results:NAME from SOURCE -->`` ... ``<!-- /results:NAME -->``: what lies
between the markers is the ``markdown`` of docs/results/NAME.json, which its program wrote
into its results (an experiment's table and findings, a report). ``--collect ROOT`` copies
ROOT/SOURCE (a result folder's results.json, or a .json file) to docs/results/NAME.json,
without the run's config and member paths. This file knows no result: a new block is a new
pair of markers.

A block may show a view of that markdown instead, given after SOURCE as ``key=a,b``
options: ``columns=`` keeps these table columns (tables lacking one are left out),
``rows=`` the table rows whose first cell is one of these, ``lines=`` the bullet lines whose
first word is one of these (a view shows no other line outside its tables). A value holds
no spaces. The README's headline is such a view of the table in docs/results.md.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from common.errors import UsageError
from common.markdown import table

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCUMENTS = (README, REPO / "docs" / "results.md")
RESULTS = REPO / "docs" / "results"
BLOCK = re.compile(
    r"(<!-- results:(\w+) from (\S+)((?: \w+=\S+)*) -->\n)(.*?)(<!-- /results:\2 -->)", re.S
)
VIEW_KEYS = ("columns", "rows", "lines")


def blocks(text: str) -> dict[str, str]:
    """NAME -> SOURCE of every block of ``text``; a NAME given two sources is refused."""
    found: dict[str, str] = {}
    for match in BLOCK.finditer(text):
        name, source = match.group(2), match.group(3)
        if found.setdefault(name, source) != source:
            raise UsageError(
                f"block results:{name} comes from both {found[name]} and {source}: "
                "give one source, or name the second block differently"
            )
    return found


def load(name: str, results_dir: Path = RESULTS) -> dict:
    path = results_dir / f"{name}.json"
    if not path.is_file():
        raise UsageError(
            f"{path} is missing: run what makes it, then python -m tools.readme --collect <root>"
        )
    results = json.loads(path.read_text())
    if not isinstance(results.get("markdown"), str):
        raise UsageError(
            f"{path} has no markdown: it predates the findings in results.json; rerun what "
            "makes it, then python -m tools.readme --collect <root>"
        )
    return results


def options(text: str, name: str) -> dict[str, list[str]]:
    """The view options of a block's opening marker (`` key=a,b`` after its SOURCE)."""
    found = dict(option.split("=", 1) for option in text.split())
    unknown = sorted(set(found) - set(VIEW_KEYS))
    if unknown:
        raise UsageError(
            f"block results:{name} has unknown option {unknown[0]}=: use {', '.join(VIEW_KEYS)}"
        )
    return {key: value.split(",") for key, value in found.items()}


def cells(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def view(markdown: str, keep: dict[str, list[str]], name: str = "view") -> str:
    """The part of ``markdown`` that ``keep`` (a block's options) names; an option that
    keeps nothing (a renamed column, a row or bullet no longer there) is refused."""
    out: list[str] = []
    shown = {"columns": 0, "rows": 0, "lines": 0}
    lines = markdown.splitlines()
    i = 0
    while i < len(lines):
        if not lines[i].startswith("|"):
            words = lines[i].split()
            if words[:1] == ["-"] and len(words) > 1 and words[1] in keep.get("lines", []):
                out.append(lines[i])
                shown["lines"] += 1
            i += 1
            continue
        end = i
        while end < len(lines) and lines[end].startswith("|"):
            end += 1
        header, rule, rows = cells(lines[i]), cells(lines[i + 1]), lines[i + 2 : end]
        columns = keep.get("columns", header)
        if set(columns) <= set(header):
            picked = [header.index(c) for c in columns]
            rows = [cells(r) for r in rows]
            rows = [r for r in rows if "rows" not in keep or r[0] in keep["rows"]]
            align = "".join("r" if rule[c].endswith(":") else "l" for c in picked)
            out += ["", table(columns, ([r[c] for c in picked] for r in rows), align), ""]
            shown["columns"] += 1
            shown["rows"] += len(rows)
        i = end
    empty = [key for key in keep if not shown[key]]
    if empty:
        raise UsageError(
            f"block results:{name}: {empty[0]}={','.join(keep[empty[0]])} keeps nothing of "
            "its markdown: name what its tables and bullets hold"
        )
    return re.sub(r"\n{3,}", "\n\n", "\n".join(out)).strip("\n")


def render(text: str, results_dir: Path = RESULTS) -> str:
    """``text`` (a document's content) with every results block filled from its file."""

    def fill(match: re.Match) -> str:
        name = match.group(2)
        body = load(name, results_dir)["markdown"].rstrip()
        if match.group(4):
            body = view(body, options(match.group(4), name), name)
        return f"{match.group(1)}{body}\n{match.group(6)}"

    return BLOCK.sub(fill, text)


def strip(results: dict) -> dict:
    """What the documents need of a results.json: no config, no member file paths."""
    keep = {k: v for k, v in results.items() if k not in ("config", "members", "pairs")}
    members = results.get("members")
    if members and all(isinstance(m, str) for m in members):  # the diversity report's names
        keep["members"] = members
    elif members is not None:
        keep["member_count"] = len(members)
    return keep


def collect(root: Path, text: str, results_dir: Path = RESULTS) -> list[Path]:
    """Copy (stripped) each block's source under ``root`` to ``results_dir``/NAME.json."""
    results_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, source in blocks(text).items():
        path = root / source
        path = path if path.suffix == ".json" else path / "results.json"
        if not path.is_file():
            print(f"readme: {path} is missing: block {name} keeps its committed results")
            continue
        out = results_dir / f"{name}.json"
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(strip(json.loads(path.read_text())), indent=1) + "\n")
        tmp.replace(out)
        written.append(out)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tools.readme", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--collect", metavar="ROOT", type=Path, help="paths.root of the runs")
    parser.add_argument("--check", action="store_true", help="exit 1 when a document is stale")
    args = parser.parse_args(argv)
    texts = {doc: doc.read_text() for doc in DOCUMENTS}
    if args.collect:
        for path in collect(args.collect, "\n".join(texts.values())):
            print(f"readme: {path}")
    stale = []
    for doc, text in texts.items():
        rendered = render(text)
        if rendered == text:
            continue
        stale.append(doc.relative_to(REPO))
        if not args.check:
            tmp = doc.with_suffix(".md.tmp")
            tmp.write_text(rendered)
            tmp.replace(doc)
            print(f"readme: {doc.relative_to(REPO)} re-rendered")
    if args.check and stale:
        names = ", ".join(map(str, stale))
        print(f"readme: {names} out of date with docs/results/: run python -m tools.readme")
        return 1
    return 0


if __name__ == "__main__":
    from common.entry import one_line_errors

    with one_line_errors("tools.readme"):
        sys.exit(main())
