"""PGP's member as the official code has it (issue 25): one sample count in training and at
inference, k-means from random samples on steps 0::3, the 15-node traversal horizon, the
official selective aggregation (heads) and GAT (dot-product attention over the graph)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_dir

import train  # noqa: F401 (registers the config schema that configs/train.yaml names)
from common.settings import build
from data.batch import FUTURE_STEPS
from models.pgp.aggregator import TraversalAttention, traverse
from models.pgp.encoder import NodeGraphAttention, graph_edges
from models.pgp.modes import KMeansModes, KMeansSettings
from tests.fixtures.batch import random_batch
from tests.helpers import REPO

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def member_from_config(*overrides: str):
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=["seed=0", "model=pgp", *overrides])
    torch.manual_seed(0)
    return build(cfg.model.module, "model.module", dropout=0.0)


def trajectories(rows: list[dict[int, float]]) -> torch.Tensor:
    """Samples [1, S, T * 2]: x = value at the given steps (0 elsewhere), y = 0."""
    traj = torch.zeros(1, len(rows), FUTURE_STEPS, 2)
    for s, steps in enumerate(rows):
        for step, value in steps.items():
            traj[0, s, step, 0] = value
    return traj.flatten(2)


def test_kmeans_clusters_on_steps_0_3_6_9_as_pgp():
    """Samples agree in pairs on steps 0::3 and in other pairs on steps 2::3: PGP's 0::3
    groups {a, b} and {c, d}; reading 2::3 (the old code) would group {a, c}, {b, d}."""
    first, last = {t: 10.0 for t in range(0, 12, 3)}, {t: 10.0 for t in range(2, 12, 3)}
    samples = trajectories([{}, last, first, {**first, **last}])  # a, b, c, d
    modes = KMeansModes(2, KMeansSettings(kmeans_iters=5, probabilities="size")).eval()
    traj, _ = modes(samples)
    x = traj[0, :, :, 0]
    x = x[x[:, 0].argsort()]  # the cluster with x = 0 at step 0 first
    expected = torch.zeros(2, FUTURE_STEPS)
    expected[:, 2::3] = 5.0  # each cluster: one sample at 10, one at 0 on steps 2::3
    expected[1, 0::3] = 10.0
    torch.testing.assert_close(x, expected)


def test_kmeans_starts_from_random_samples_not_from_the_outlier():
    """Two groups of ten samples (x near 0 and near 10) and one outlier at x = 100, K = 2.
    Farthest-point starts (the old code) always start a cluster at the outlier and end
    with it alone; PGP's random starts land in the two groups in most draws, which ends
    with {group 0}, {group 10 + outlier}."""
    values = [0.1 * i for i in range(10)] + [10 + 0.1 * i for i in range(10)] + [100.0]
    samples = trajectories([dict.fromkeys(range(FUTURE_STEPS), v) for v in values])
    modes = KMeansModes(2, KMeansSettings(kmeans_iters=20, probabilities="size")).train()
    alone = 0
    for seed in range(20):
        torch.manual_seed(seed)  # training: starts from the global RNG
        traj, _ = modes(samples)
        alone += int((traj[0, :, 0, 0] > 99.0).any())
    assert alone <= 8, f"the outlier was a cluster of its own in {alone} of 20 draws"
    # At eval the starts come from the pass's seeded generator: passes repeat exactly.
    modes.eval()
    again = [modes(samples, torch.Generator().manual_seed(3))[0] for _ in range(2)]
    torch.testing.assert_close(again[0], again[1], rtol=0, atol=0)


def test_training_validation_and_eval_cluster_the_same_number_of_samples():
    """The loss reads k-means means of as many samples as the proposals are made of (the
    old demo config clustered 32 while training and 1000 at eval)."""
    model = member_from_config()
    seen = []
    original = model.decoder.modes.forward

    def spy(samples, *generator):
        seen.append(samples.shape[1])
        return original(samples, *generator)

    model.decoder.modes.forward = spy
    batch = random_batch(2, seed=4)
    model.train()(batch)
    model.eval()(batch)
    budgets = model.hparams.traversal
    assert seen[0] == seen[1] == budgets["samples_eval"] == budgets["samples_val"]


@pytest.mark.parametrize("scale", ["demo", "official"])
def test_traversals_have_pgps_horizon_of_15_nodes(scale):
    model = member_from_config(*([f"model.scale={scale}"] if scale != "demo" else [])).eval()
    batch = random_batch(2, seed=5)
    graph = model.encoder(batch)
    draws = model.draws(batch)
    traversals = model.aggregator(batch, graph, draws)
    assert traversals.visited.shape == (2, draws.count, 15)


def test_traversal_keys_stay_distinct_when_15_slots_would_overflow_int64():
    """Out-degree 20 (a table 21 wide): 21^15 > 2^63, so keys are renumbered on the way."""
    torch.manual_seed(0)
    nodes, width = 30, 21
    dest = torch.randint(0, nodes, (nodes, width))
    dest[:, 0] = -1  # column 0: the goal
    logits = torch.zeros(nodes, width)
    logits[:, 0] = -6.0  # rarely stop: most traversals run all 15 steps
    start = torch.randint(0, nodes, (3, 400))
    visited, key = traverse(start, torch.log_softmax(logits, -1), dest, 15)
    flat, keys = visited.flatten(0, 1), key.flatten()
    assert (visited[..., -1] >= 0).float().mean() > 0.5
    owner = torch.arange(3).repeat_interleave(400)
    rows = torch.cat([owner.unsqueeze(1), flat], 1)
    assert len(keys.unique()) == len(torch.unique(rows, dim=0))
    for k in keys.unique():
        assert (flat[keys == k] == flat[keys == k][0]).all()


def test_multi_head_traversal_attention_is_per_head_softmax_over_the_traversal():
    """PGP's 32-head attention (here 4 heads of 2 channels): each head's softmax over the
    visited nodes (plus positions), queried by the target, its values concatenated."""
    torch.manual_seed(1)
    att = TraversalAttention(hidden=6, length=3, dropout=0.0, heads=4, width=8)
    nodes, target = torch.randn(5, 6), torch.randn(2, 6)
    visited = torch.tensor([[0, 1, -1], [3, 4, 2], [2, -1, -1]])
    owner, node_owner = torch.tensor([0, 1, 1]), torch.tensor([0, 0, 1, 1, 1])
    got = att(nodes, target, visited, owner, node_owner)
    for u in range(3):
        ids = visited[u][visited[u] >= 0]
        x = nodes[ids] + att.position.weight[: len(ids)]
        q = att.q(target[owner[u]]).view(4, 2)
        k, v = att.k(x).view(-1, 4, 2), att.v(x).view(-1, 4, 2)
        weight = torch.softmax((k * q).sum(-1) / math.sqrt(2), dim=0)  # [L, heads]
        expected = (weight.unsqueeze(-1) * v).sum(0).flatten()
        torch.testing.assert_close(got[u], expected)


def test_pgp_gat_is_dot_product_attention_over_edges_both_ways_and_self():
    """Nodes 0 -> 1 (successor), 1 ~ 2 (proximal): node 0 attends over {0, 1}, node 1 over
    {0, 1, 2}, node 2 over {1, 2}; the attention output is projected and added."""
    graph = SimpleNamespace(  # the three fields graph_edges reads
        lanes=torch.zeros(3, 20, 5),
        succ_edge_index=torch.tensor([[0], [1]]),
        prox_edge_index=torch.tensor([[1, 2], [2, 1]]),
    )
    edges = graph_edges(graph)
    pairs = {(int(s), int(d)) for s, d in edges.T}
    assert pairs == {(0, 0), (1, 1), (2, 2), (0, 1), (1, 0), (1, 2), (2, 1)}
    assert edges.shape[1] == len(pairs)  # each pair once
    torch.manual_seed(0)
    layer, nodes = NodeGraphAttention(4, 0.0), torch.randn(3, 4)
    got = layer(nodes, edges)
    neighbours = {0: [0, 1], 1: [0, 1, 2], 2: [1, 2]}
    q, k, v = layer.q(nodes), layer.k(nodes), layer.v(nodes)
    for i, near in neighbours.items():
        weight = torch.softmax(k[near] @ q[i] / 2.0, dim=0)
        torch.testing.assert_close(got[i], nodes[i] + layer.out(weight @ v[near]))
