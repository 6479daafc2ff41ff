"""The SceneBatch contract: shapes and index ranges the models rely on."""

import torch

from data.batch import FUTURE_STEPS, HISTORY_STEPS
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
