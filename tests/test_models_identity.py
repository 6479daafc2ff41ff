"""models/ as one package per family (issue 24) changed no number of any member.

tests/fixtures/members_before.pt holds, for each family and decoder, what the member
computed before the restructure (written by tests/fixtures/members_before.py from commit
bbb3276): its fresh weights (seed 0) and, with every parameter perturbed, its outputs,
losses and gradients on one tiny-world batch, with and without dropout. Here the same
members are built by today's code (the old flat options grouped as today's settings) and
the old weights are loaded under today's names (WEIGHT_NAMES: the name mapping). With
MBRM_EXACT_MODELS=1 on the fixture's kind of CPU every number must come out bit for bit;
otherwise traj, prob and losses are compared to float tolerance and the digests of the
other fields are not compared (see Compare).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest
import torch

from data.batch import SceneBatch
from models.laformer import member as laformer
from models.lapred import member as lapred
from models.pgp import member as pgp
from tests.fixtures.members_before import PERTURB, SEEDS, digest

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FIXTURE = Path(__file__).parent / "fixtures" / "members_before.pt"
FAMILIES = {"lapred": lapred, "pgp": pgp, "laformer": laformer}
# Issue 25 changed the families' own (xy) members on purpose: their losses and parts now
# follow the official code (docs/members.md); tests/test_models_pinned.py pins them.
CHANGED_ON_PURPOSE = {"lapred-xy", "pgp-xy", "laformer-xy"}
MEMBERS = [
    f"{family}-{decoder}"
    for family in FAMILIES
    for decoder in ("xy", "path")
    if f"{family}-{decoder}" not in CHANGED_ON_PURPOSE
]
TOP_LEVEL = ("num_modes", "hidden", "lr", "weight_decay", "dropout", "aggregator")
# Old option names that a settings group now spells differently.
OPTION_NAMES = {
    "pgp-path": {
        "traversals_train": "samples_train",
        "traversals_val": "samples_val",
        "traversals_eval": "samples_eval",
    },
}


def moved(**parts: str) -> dict[str, str]:
    """{old top-level module: its part today} for modules that only moved into a part."""
    return {f"{old}.": f"{part}.{old}." for part, names in parts.items() for old in names.split()}


# Output fields that moved: old name -> today's path (attribute by attribute).
OUTPUT_NAMES = {
    "laformer-path": {
        "pair_loc": "pairs.loc",
        "pair_scale": "pairs.scale",
        "pair_traj": "pairs.traj",
        "pair_lateral": "pairs.lateral",
        "mode_logits": "pairs.logits",
    },
}
# The name mapping: an old weight's name prefix -> today's (the longest matching one).
WEIGHT_NAMES = {
    "lapred-xy": moved(
        encoder="target_enc lane_enc lane_agent_enc tfe",
        aggregator="attention",
        decoder="heads dest shape scorer",
    ),
    "lapred-path": moved(
        encoder="target_enc lane_enc lane_agent_enc lane_feature",
        aggregator="attn_score",
        decoder="head_embedding profile scorer",
    ),
    "pgp-xy": {
        "graph.": "encoder.",
        "policy.": "aggregator.policy.",
        "aggregate.": "aggregator.attention.",
        **moved(decoder="hidden out"),
    },
    "pgp-path": {
        "graph.": "encoder.",
        "policy.": "aggregator.policy.",
        "agg_q.": "aggregator.attention.q.",
        "agg_k.": "aggregator.attention.k.",
        "agg_v.": "aggregator.attention.v.",
        "decoder.": "decoder.profile.",
        **moved(decoder="latent_codes prior"),
    },
    "laformer-xy": {
        "scene.": "encoder.",
        **moved(
            aggregator="lane_att_value lane_att_norm dense_hidden dense_out topk_proj aggregate",
            decoder="mode_proj with_z gru loc scale pi traj_embed traj_embed2 refine_gru delta",
        ),
    },
    "laformer-path": {
        "decoder.": "decoder.gru.",
        **moved(
            encoder="agent_enc agent_type lane_enc agent_to_lane lane_to_agent",
            aggregator="step_embed score_q score_k route_embed route_correction dense_weight",
            decoder="mode_embed dec_init dec_out mode_scorer refiner",
        ),
    },
}


def new_name(member: str, old: str) -> str:
    table = WEIGHT_NAMES[member]
    prefixes = [p for p in table if old.startswith(p) or old == p[:-1]]  # a bare parameter
    assert prefixes, f"{member}: no new name for the old weight {old}"
    prefix = max(prefixes, key=len)
    return (table[prefix] + old[len(prefix) :]) if old != prefix[:-1] else table[prefix][:-1]


def new_options(member: str, old: dict) -> dict:
    """The old flat options as today's: top-level ones kept, the rest in their groups."""
    family, decoder = member.split("-")
    rest = {OPTION_NAMES.get(member, {}).get(k, k): v for k, v in old.items() if k != "decoder"}
    options = {k: rest.pop(k) for k in TOP_LEVEL if k in rest}
    groups = FAMILIES[family].DESIGNS[decoder].groups
    for group, schema in groups.items():
        options[group] = {
            f.name: rest.pop(f.name) for f in dataclasses.fields(schema) if f.name in rest
        }
    assert rest == {}, f"{member}: old options without a place today: {sorted(rest)}"
    return options


@pytest.fixture(scope="module")
def before() -> dict:
    return torch.load(FIXTURE, weights_only=True)


@pytest.fixture(scope="module")
def batch(before) -> SceneBatch:
    return SceneBatch(**before["batch"])


def build(before: dict, member: str, dropout: float = 0.0):
    family, decoder = member.split("-")
    options = new_options(member, before["members"][member]["hparams"])
    torch.manual_seed(SEEDS["init"])
    return FAMILIES[family].build(decoder=decoder, **{decoder: {**options, "dropout": dropout}})


def old_weights(before: dict, member: str) -> dict[str, torch.Tensor]:
    return {new_name(member, k): v for k, v in before["members"][member]["init"].items()}


class Compare:
    """Bit for bit only where asked (MBRM_EXACT_MODELS=1, on the fixture's machine); else to
    float tolerance (tensors) and not at all (digests): CPUs of the same SIMD level (an
    Intel and an AMD, both AVX2) already differ in the last bits."""

    def __init__(self, before: dict):
        same_kind = before["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        self.exact = same_kind and os.environ.get("MBRM_EXACT_MODELS") == "1"

    def tensor(self, new: torch.Tensor, old: torch.Tensor, what: str) -> None:
        if self.exact:
            assert torch.equal(new, old), f"{what}: max |diff| {(new - old).abs().max():.3g}"
        else:
            torch.testing.assert_close(new, old, rtol=1e-4, atol=1e-5, msg=what)

    def digest(self, new: torch.Tensor, old: str, what: str) -> None:
        if self.exact:
            assert digest(new) == old, f"{what} differs"

    def output(self, out, old: dict, what: str, renamed: dict) -> None:
        self.tensor(out.traj, old["traj"], f"{what}.traj")
        self.tensor(out.prob, old["prob"], f"{what}.prob")
        for name, value in old["digests"].items():
            field = out
            for part in renamed.get(name, name).split("."):
                field = getattr(field, part)
            self.digest(field, value, f"{what}.{name}")

    def losses(self, new: dict, old: dict, what: str) -> None:
        assert new.keys() == old.keys(), what
        for name in old:
            self.tensor(new[name].detach(), old[name], f"{what}[{name}]")


@pytest.mark.parametrize("member", MEMBERS)
def test_a_fresh_member_has_the_old_initial_weights(before, member):
    """Parts are built in the old order: the same seed gives the same weights."""
    model = build(before, member)
    expected = old_weights(before, member)
    state = model.state_dict()
    assert state.keys() == expected.keys()
    for name, value in expected.items():
        assert torch.equal(state[name], value), name


@pytest.mark.parametrize("member", MEMBERS)
def test_old_weights_give_the_old_outputs_losses_and_gradients(before, batch, member):
    old, compare = before["members"][member], Compare(before)
    renamed = OUTPUT_NAMES.get(member, {})
    model = build(before, member)
    model.load_state_dict(old_weights(before, member))
    params = dict(model.named_parameters())
    g = torch.Generator().manual_seed(SEEDS["perturb"])
    with torch.no_grad():  # the fixture's perturbation, in the old parameter order
        for name in old["grads"]:
            p = params[new_name(member, name)]
            p.add_(PERTURB * torch.randn(p.shape, generator=g))

    model.eval()
    with torch.no_grad():
        compare.output(model(batch), old["eval"], "eval", renamed)
    model.train()
    torch.manual_seed(SEEDS["train"])
    out = model(batch)
    losses = model.losses(batch, out)
    losses["loss"].backward()
    compare.output(out, old["train"], "train", renamed)
    compare.losses(losses, old["train_losses"], "train losses")
    for name, value in old["grads"].items():
        compare.digest(params[new_name(member, name)].grad, value, f"grad of {name}")

    mc = build(before, member, dropout=0.1)
    mc.load_state_dict(model.state_dict())
    mc.train()
    torch.manual_seed(SEEDS["dropout_train"])
    compare.losses(mc.losses(batch, mc(batch)), old["dropout_train_losses"], "dropout losses")
    torch.manual_seed(SEEDS["passes"])
    traj, prob = mc.predict_proposals(batch, passes=2)
    compare.tensor(traj, old["dropout_passes"]["traj"], "MC-dropout traj")
    compare.tensor(prob, old["dropout_passes"]["prob"], "MC-dropout prob")
