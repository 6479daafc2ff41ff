"""The SceneBatch contract: shapes and index ranges the models rely on."""

import torch

from data.batch import (
    AGENT_FEATURES,
    CANDIDATE_POINTS,
    CANDIDATES,
    FUTURE_STEPS,
    HISTORY_STEPS,
    LANE_FEATURES,
    LANE_SEGMENT_POSES,
    VECTOR_FEATURES,
    VECTOR_POINTS,
    SceneBatch,
    SceneSample,
)
from tests.fixtures.batch import random_batch


def test_random_batch_is_consistent():
    batch = random_batch(batch_size=5, seed=1)
    B = batch.size
    assert B == 5
    assert batch.hist.shape[:2] == (B, HISTORY_STEPS)
    assert batch.gt.shape == (B, FUTURE_STEPS, 2)
    for name in ("agents", "lanes", "vec"):
        rows = getattr(batch, name).shape[0]
        owner = getattr(batch, f"{name}_batch" if name != "vec" else "vec_batch")
        assert owner.shape == (rows,)
        assert int(owner.max()) < B
    n_lanes = batch.lanes.shape[0]
    for edges in (batch.succ_edge_index, batch.prox_edge_index):
        assert edges.shape[0] == 2
        assert int(edges.max()) < n_lanes
        # Edges never cross samples.
        assert torch.equal(batch.lanes_batch[edges[0]], batch.lanes_batch[edges[1]])
    # Every future step is labelled on exactly one lane vector per sample.
    per_sample = torch.zeros(B, FUTURE_STEPS).index_add_(
        0, batch.vec_batch, batch.vec_label.float()
    )
    assert torch.equal(per_sample, torch.ones(B, FUTURE_STEPS))
    assert bool(batch.cand_mask[torch.arange(B), batch.cand_label].all())


def test_to_moves_tensors_and_keeps_metadata():
    batch = random_batch(batch_size=2)
    moved = batch.to("cpu")
    assert moved.tokens == batch.tokens
    assert torch.equal(moved.gt, batch.gt)


def _sample(token: str, agents: int, lanes: int, vectors: int, succ, agent_lane):
    """A SceneSample with the given node counts and local edges; features are row numbers."""
    H, T = HISTORY_STEPS, FUTURE_STEPS

    def rows(n, *shape):
        return (
            torch.arange(n, dtype=torch.float32).reshape(n, *([1] * len(shape))).expand(n, *shape)
        )

    return SceneSample(
        hist=torch.zeros(1, H, AGENT_FEATURES),
        hist_mask=torch.ones(1, H, dtype=torch.bool),
        gt=torch.zeros(1, T, 2),
        pose=torch.zeros(1, 3),
        token=token,
        map_name="m",
        agents=rows(agents, H, AGENT_FEATURES),
        agents_mask=torch.ones(agents, H, dtype=torch.bool),
        agents_type=torch.zeros(agents, dtype=torch.long),
        lanes=rows(lanes, LANE_SEGMENT_POSES, LANE_FEATURES),
        lanes_mask=torch.ones(lanes, LANE_SEGMENT_POSES, dtype=torch.bool),
        lane_is_start=torch.zeros(lanes, dtype=torch.bool),
        lane_visit=torch.full((lanes,), -1),
        succ_edge_index=torch.tensor(succ, dtype=torch.long).reshape(-1, 2).T,
        prox_edge_index=torch.zeros(2, 0, dtype=torch.long),
        agent_lane_edge_index=torch.tensor(agent_lane, dtype=torch.long).reshape(-1, 2).T,
        cand=torch.zeros(1, CANDIDATES, CANDIDATE_POINTS, 2),
        cand_mask=torch.ones(1, CANDIDATES, dtype=torch.bool),
        cand_label=torch.tensor([0]),
        cand_agent=torch.zeros(1, CANDIDATES, H, AGENT_FEATURES),
        cand_agent_mask=torch.zeros(1, CANDIDATES, H, dtype=torch.bool),
        vec=rows(vectors, VECTOR_POINTS, VECTOR_FEATURES),
        vec_label=torch.zeros(vectors, T, dtype=torch.bool),
    )


def test_collate_offsets_edges_by_the_rows_of_earlier_samples():
    first = _sample("a", agents=2, lanes=3, vectors=1, succ=[(0, 1), (1, 2)], agent_lane=[(1, 2)])
    empty = _sample("b", agents=0, lanes=1, vectors=0, succ=[], agent_lane=[])
    last = _sample("c", agents=1, lanes=2, vectors=2, succ=[(1, 0)], agent_lane=[(0, 1)])
    batch = SceneBatch.collate([first, empty, last])
    assert batch.size == 3 and batch.tokens == ["a", "b", "c"]
    # lanes: a -> rows 0-2, b -> row 3, c -> rows 4-5; agents: a -> 0-1, c -> 2
    assert batch.succ_edge_index.tolist() == [[0, 1, 5], [1, 2, 4]]
    assert batch.agent_lane_edge_index.tolist() == [[1, 2], [2, 5]]
    assert batch.prox_edge_index.shape == (2, 0)
    assert batch.lanes_batch.tolist() == [0, 0, 0, 1, 2, 2]
    assert batch.agents_batch.tolist() == [0, 0, 2]
    assert batch.vec_batch.tolist() == [0, 2, 2]
    assert batch.lanes[:, 0, 0].tolist() == [0, 1, 2, 0, 0, 1]  # rows in sample order
    assert batch.cand.shape == (3, CANDIDATES, CANDIDATE_POINTS, 2)
    assert batch.agents.dtype == torch.float32 and batch.succ_edge_index.dtype == torch.long
