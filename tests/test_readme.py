"""The README's result tables and number-comparing sentences are rendered from the committed
docs/results/*.json (experiments.readme): any hand edit, or a stale result file, fails here."""

from __future__ import annotations

import re

import pytest

from experiments.readme import _BLOCK, BLOCKS, README, render


def blocks(text: str) -> dict[str, str]:
    return {m.group(2): m.group(3) for m in _BLOCK.finditer(text)}


def test_readme_blocks_equal_their_render_from_docs_results():
    text = README.read_text()
    assert render(text) == text, "README.md is stale: run python -m experiments.readme"


def test_every_results_block_is_in_the_readme():
    assert sorted(blocks(README.read_text())) == sorted(BLOCKS)


@pytest.mark.parametrize("name", sorted(BLOCKS))
def test_a_hand_edited_number_in_a_block_fails(name):
    text = README.read_text()
    body = blocks(text)[name]
    number = re.search(r"\d+\.\d{3}", body) or re.search(r"\d+ s\b", body)
    assert number is not None, f"block {name} shows no number"
    digit = number.start() if number.group().endswith(" s") else number.end() - 1
    wrong = str((int(body[digit]) + 1) % 10)
    edited_body = body[:digit] + wrong + body[digit + 1 :]
    edited = text.replace(body, edited_body, 1)
    assert edited != text
    assert render(edited) != edited  # the render puts the committed number back
    assert render(edited) == text
