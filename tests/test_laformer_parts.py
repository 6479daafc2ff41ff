"""LAformer's parts against the official code's definitions (issue 25): its transformer
decoder layers are torch's nn.TransformerDecoderLayer, its loss reduces as the official
one does, and the mode loss does not reach the dense lane scorer through the scores."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch import nn

from data.batch import FUTURE_STEPS
from models.laformer.decoder_xy import LAformerOutput
from models.laformer.losses import LAformerLoss
from tests.fixtures.batch import random_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")

D, HEADS, FF = 8, 2, 8


def torch_layer(mine) -> nn.TransformerDecoderLayer:
    """torch's post-norm decoder layer with `mine`'s weights."""
    ref = nn.TransformerDecoderLayer(D, HEADS, FF, dropout=0.0, batch_first=True).eval()

    def copy(dst: nn.MultiheadAttention, src):
        dst.in_proj_weight.data = torch.cat([src.q.weight, src.k.weight, src.v.weight]).data
        dst.in_proj_bias.data = torch.cat([src.q.bias, src.k.bias, src.v.bias]).data
        dst.out_proj.weight.data, dst.out_proj.bias.data = src.out.weight.data, src.out.bias.data

    copy(ref.self_attn, mine.self_attn)
    copy(ref.multihead_attn, mine.cross_attn)
    ref.linear1.load_state_dict(mine.ff[0].state_dict())
    ref.linear2.load_state_dict(mine.ff[3].state_dict())
    for i, norm in enumerate((ref.norm1, ref.norm2, ref.norm3)):
        norm.load_state_dict(mine.norms[i].state_dict())
    return ref


def ragged(counts):
    """Packed rows of samples with `counts` rows each, and their LaneGroups (2 groups)."""
    from models.laformer.transformer import LaneGroups

    batch = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    return torch.randn(len(batch), D), batch, LaneGroups.of(batch, len(counts), groups=2)


def test_lane_layer_is_torchs_decoder_layer_per_sample():
    from models.laformer.transformer import LaneLayer

    torch.manual_seed(0)
    layer = LaneLayer(D, HEADS, FF, 0.0, self_attention=True).eval()
    ref = torch_layer(layer)
    counts = [5, 0, 3, 7]
    lanes, batch, groups = ragged(counts)
    agents, agents_mask = torch.randn(4, 3, D), torch.tensor([[1, 1, 0]] * 4, dtype=torch.bool)
    out = layer(lanes, groups, agents, agents_mask)
    for b in (0, 2, 3):
        rows = batch == b
        expected = ref(
            lanes[rows].unsqueeze(0),
            agents[b : b + 1],
            memory_key_padding_mask=~agents_mask[b : b + 1],
        )[0]
        torch.testing.assert_close(out[rows], expected, atol=1e-5, rtol=1e-5)


def test_set_layer_attending_lanes_is_torchs_decoder_layer():
    from models.laformer.transformer import SetLayer

    torch.manual_seed(1)
    layer = SetLayer(D, HEADS, FF, 0.0).eval()
    ref = torch_layer(layer)
    lanes, batch, groups = ragged([4, 6, 2])
    agents = torch.randn(3, 2, D)
    mask = torch.ones(3, 2, dtype=torch.bool)
    out = layer.to_lanes(agents, mask, lanes, groups)
    for b in range(3):
        expected = ref(agents[b : b + 1], lanes[batch == b].unsqueeze(0))[0]
        torch.testing.assert_close(out[b], expected, atol=1e-5, rtol=1e-5)


def test_one_key_memory_is_the_keys_projected_value_for_every_query():
    """The dense scoring layer's memory is the target alone: torch's layer gives the same."""
    from models.laformer.transformer import Attention, LaneLayer

    torch.manual_seed(2)
    layer = LaneLayer(D, HEADS, FF, 0.0, self_attention=True, one_key=True).eval()
    full = Attention(D, HEADS)  # the q and k a one-key attention does without
    full.v.load_state_dict(layer.cross_attn.v.state_dict())
    full.out.load_state_dict(layer.cross_attn.out.state_dict())
    layer.cross_attn, one_key = full, layer.cross_attn
    ref = torch_layer(layer)
    layer.cross_attn = one_key
    lanes, batch, groups = ragged([3, 5])
    local = torch.randn(2, 1, D)
    out = layer(lanes, groups, local, torch.ones(2, 1, dtype=torch.bool))
    for b in range(2):
        expected = ref(lanes[batch == b].unsqueeze(0), local[b : b + 1])[0]
        torch.testing.assert_close(out[batch == b], expected, atol=1e-5, rtol=1e-5)


def test_lane_groups_round_trip_with_an_empty_sample():
    lanes, batch, groups = ragged([2, 0, 9, 4, 1])
    padded = groups.pad(lanes)
    assert sum(int(m.sum()) for m in groups.mask) == lanes.shape[0]
    torch.testing.assert_close(groups.unpad(padded), lanes)
    assert groups.dense_mask.sum(1).tolist() == [2, 0, 9, 4, 1]


def one_mode_output(batch, lane_log_prob) -> LAformerOutput:
    """One mode at the origin with unit Laplace scales, no refinement."""
    B, T = batch.size, FUTURE_STEPS
    zeros = torch.zeros(B, 1, T, 2)
    return LAformerOutput(
        traj=zeros,
        prob=torch.ones(B, 1),
        loc=zeros,
        scale=torch.ones(B, 1, T, 2),
        mode_logits=torch.zeros(B, 1),
        lane_log_prob=lane_log_prob,
        lane_mask=torch.ones(B, lane_log_prob.shape[-1], dtype=torch.bool),
        keep=torch.ones(batch.vec.shape[0], dtype=torch.bool),
        refined=False,
    )


def test_laplace_nll_sums_x_and_y_and_lane_nll_sums_the_steps():
    batch = random_batch(1, seed=3)
    V = batch.vec.shape[0]
    batch.gt = torch.tensor([1.0, 2.0]).expand(1, FUTURE_STEPS, 2).clone()
    batch.vec_label = torch.zeros(V, FUTURE_STEPS, dtype=torch.bool)
    batch.vec_label[0] = True  # vector 0 is the label at every step
    uniform = torch.full((1, FUTURE_STEPS, V), -math.log(V))
    terms = LAformerLoss()(batch, one_mode_output(batch, uniform))
    # Per step: (log 2 + |1 - 0| / 1) + (log 2 + |2 - 0| / 1), summed over x and y.
    torch.testing.assert_close(terms["laplace"], torch.tensor(2 * math.log(2) + 3))
    # log V per step, summed over the 12 steps (LAformer's F.nll_loss(...).sum(dim=1)).
    torch.testing.assert_close(terms["lane"], torch.tensor(FUTURE_STEPS * math.log(V)))
    torch.testing.assert_close(terms["mode"], torch.tensor(0.0))
    loss = 2 * math.log(2) + 3 + 0.9 * FUTURE_STEPS * math.log(V)
    torch.testing.assert_close(terms["loss"], torch.tensor(loss))


def test_lane_nll_skips_the_steps_without_a_label():
    batch = random_batch(2, seed=4)
    V = batch.vec.shape[0]
    batch.vec_label = torch.zeros(V, FUTURE_STEPS, dtype=torch.bool)
    first = int((batch.vec_batch == 0).nonzero()[0])
    batch.vec_label[first, :3] = True  # sample 0: three labelled steps; sample 1: none
    widest = int(torch.bincount(batch.vec_batch).max())  # the padded [B, T, V] width
    log_prob = torch.full((2, FUTURE_STEPS, widest), -2.0)
    terms = LAformerLoss()(batch, one_mode_output(batch, log_prob))
    torch.testing.assert_close(terms["lane"], torch.tensor(3 * 2.0))


def test_mode_loss_does_not_reach_the_dense_lane_scores():
    """The mode scorer reads the dense scores (lane agreement) as a fixed input."""
    from models.laformer.member import LAformerMember

    torch.manual_seed(0)
    model = LAformerMember(hidden=16).train()
    batch = random_batch(3, seed=5)
    scene = model.encoder(batch)
    scores = model.aggregator(batch, scene)
    leaf = scores.lane_log_prob.detach().requires_grad_()
    out = model.decoder(batch, scene, dataclasses.replace(scores, lane_log_prob=leaf))
    (grad,) = torch.autograd.grad(out.mode_logits.sum(), leaf, allow_unused=True)
    assert grad is None or grad.abs().max() == 0


def test_split_layers_equal_the_layers_on_the_concatenation():
    """concat_linear (the dense scorer's layers) and the refinement's trajectory GRU (past
    once per sample) compute what LAformer's layers compute on the concatenated inputs."""
    from models.laformer.member import LAformerMember
    from models.layers import POSITION_SCALE, concat_linear

    torch.manual_seed(3)
    linear = nn.Linear(2 + 3 + 4, 5)
    per_sample, a, b = torch.randn(2, 2), torch.randn(6, 3), torch.randn(6, 4)
    batch = torch.tensor([0, 0, 1, 1, 1, 0])
    expected = linear(torch.cat([per_sample[batch], a, b], -1))
    parts = [(per_sample, batch), (a, None), (b, None)]
    torch.testing.assert_close(concat_linear(linear, parts), expected)

    decoder = LAformerMember(hidden=16).decoder
    data = random_batch(2, seed=6)
    F, T = decoder.num_modes, FUTURE_STEPS
    loc = torch.randn(2 * F, T, 2) * 5
    past = (data.hist[..., :2] * data.hist_mask.unsqueeze(-1)).repeat_interleave(F, 0)
    full = torch.cat([past, loc], 1) / POSITION_SCALE
    embed = decoder.traj_embed(full)
    whole, _ = decoder.refine_gru(decoder.traj_embed2(embed) + embed)
    got = decoder.encode_trajectory(data, loc)
    torch.testing.assert_close(got, whole[:, -T:], atol=1e-5, rtol=1e-5)
