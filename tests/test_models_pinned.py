"""Each family's own (xy) member computes what tests/fixtures/members_pinned.pt pinned.

A change to a member's numbers is then a decision, not an accident: the commit that makes it
rewrites the fixture (tests/fixtures/members_pinned.py) and says why. Compared to float
tolerance (CPUs of the same SIMD level differ in the last bits); the fresh weights, which
come from the seeded RNG alone, bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from data.batch import SceneBatch
from tests.fixtures.members_before import FAMILIES
from tests.fixtures.members_pinned import BEFORE, record

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PINNED = Path(__file__).parent / "fixtures" / "members_pinned.pt"


@pytest.fixture(scope="module")
def pinned() -> dict:
    return torch.load(PINNED, weights_only=True)


@pytest.fixture(scope="module")
def batch() -> SceneBatch:
    return SceneBatch(**torch.load(BEFORE, weights_only=True)["batch"])


@pytest.mark.parametrize("family", FAMILIES)
def test_member_computes_the_pinned_numbers(pinned, batch, family):
    now, then = record(family, batch), pinned["members"][family]
    assert now["init"] == then["init"], "fresh weights differ: the parts' order or sizes changed"
    for name in ("traj", "prob"):
        torch.testing.assert_close(now["eval"][name], then["eval"][name], rtol=1e-4, atol=1e-5)
    assert now["train_losses"].keys() == then["train_losses"].keys()
    for name, value in then["train_losses"].items():
        torch.testing.assert_close(now["train_losses"][name], value, rtol=1e-4, atol=1e-5)
