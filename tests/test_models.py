"""Member models: shapes, losses, gradients, Lightning fit, MC dropout, checkpoints, configs."""

from __future__ import annotations

import math
from pathlib import Path

import hydra
import lightning as L
import pytest
import torch
from omegaconf import OmegaConf
from torch.utils.data import DataLoader

from data.batch import FUTURE_STEPS
from models.base import MemberModule
from models.baselines import ConstantVelocity
from models.errors import ModelError, NonFiniteLossError
from models.laformer import EVENT_FEATURES, LAformerMember, route_events, vectors_on_paths
from models.lapred import LaPredMember
from models.layers import batched_kmeans, cluster_means, dense_by_batch
from models.paths import decode_along
from models.pgp import PGPMember, out_edge_table
from tests.fixtures.batch import random_batch

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "model"

# Small sizes keep every test in seconds; defaults are exercised by the config test.
SMALL = {
    "lapred": (LaPredMember, dict(hidden=16)),
    "pgp": (PGPMember, dict(hidden=16, traversals_train=16, traversals_eval=24, kmeans_iters=3)),
    "laformer": (LAformerMember, dict(hidden=16)),
}
FAMILIES = sorted(SMALL)


def make(name: str, **overrides) -> MemberModule:
    cls, options = SMALL[name]
    torch.manual_seed(0)
    return cls(**{**options, **overrides})


def loader(n: int = 2, batch_size: int = 4) -> DataLoader:
    # batch_size=None: each item already is a SceneBatch, passed through unchanged.
    return DataLoader([random_batch(batch_size, seed=i) for i in range(n)], batch_size=None)


def tiny_trainer(tmp_path, **kwargs) -> L.Trainer:
    return L.Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        **kwargs,
    )


@pytest.mark.parametrize("name", FAMILIES)
def test_forward_shapes_and_probabilities(name):
    model = make(name).eval()
    batch = random_batch(5, seed=1)
    out = model(batch)
    assert out.traj.shape == (5, 10, FUTURE_STEPS, 2)
    assert out.prob.shape == (5, 10)
    assert (out.prob > 0).all()  # every mode is a proposal: zero weight means padding
    torch.testing.assert_close(out.prob.sum(1), torch.ones(5))
    assert torch.isfinite(out.traj).all()


@pytest.mark.parametrize("name", FAMILIES)
def test_losses_finite_and_gradients_reach_every_parameter(name):
    model = make(name).train()
    batch = random_batch(6, seed=2)
    losses = model.losses(batch, model(batch))
    assert "loss" in losses
    for key, value in losses.items():
        assert value.dim() == 0 and torch.isfinite(value), key
    losses["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []
    bad = [n for n, p in model.named_parameters() if not torch.isfinite(p.grad).all()]
    assert bad == []
    assert sum(float(p.grad.abs().sum()) for p in model.parameters()) > 0


@pytest.mark.parametrize("name", FAMILIES)
def test_fast_dev_run_fits_and_logs_validation_metrics(name, tmp_path):
    model = make(name)
    before = [p.detach().clone() for p in model.parameters()]
    trainer = tiny_trainer(tmp_path, fast_dev_run=True)
    trainer.fit(model, train_dataloaders=loader(), val_dataloaders=loader())
    after = list(model.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after)), "no parameter moved"
    for key in ("val/minADE_1", "val/minADE_5", "val/minADE_10", "val/minFDE_1", "val/MR_5"):
        assert key in trainer.callback_metrics, key
        assert math.isfinite(float(trainer.callback_metrics[key]))


@pytest.mark.parametrize("name", FAMILIES)
def test_mc_dropout_passes_differ_only_with_dropout(name):
    batch = random_batch(4, seed=3)
    deterministic = make(name, dropout=0.0)
    traj, prob = deterministic.predict_proposals(batch, passes=3)
    assert traj.shape == (4, 3, 10, FUTURE_STEPS, 2) and prob.shape == (4, 3, 10)
    torch.testing.assert_close(traj[:, 0], traj[:, 1], rtol=0, atol=0)
    torch.testing.assert_close(traj[:, 0], traj[:, 2], rtol=0, atol=0)
    assert not any(isinstance(m, torch.nn.Dropout) for m in deterministic.modules())

    mc = make(name, dropout=0.1)
    mc.train()  # predict_proposals must restore this afterwards
    traj, prob = mc.predict_proposals(batch, passes=3)
    assert not torch.allclose(traj[:, 0], traj[:, 1])
    torch.testing.assert_close(prob.sum(-1), torch.ones(4, 3))
    assert mc.training
    # Only dropout modules were in train mode during the passes: eval-mode output
    # (all dropout off) differs from the MC passes, and the LayerNorm/others never change.
    mc.eval()
    plain = mc(batch).traj
    assert not torch.allclose(plain, traj[:, 0])


@pytest.mark.parametrize("name", FAMILIES)
def test_non_finite_loss_names_step_and_tokens(name):
    model = make(name)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    batch = random_batch(3, seed=4)
    with pytest.raises(NonFiniteLossError, match=r"global step 0.*inst0_samp0"):
        model._shared_step(batch, "train")


@pytest.mark.parametrize("name", [*FAMILIES, "cv"])
def test_hyperparameters_are_plain_values(name):
    model = ConstantVelocity() if name == "cv" else make(name, dropout=0.1)
    plain = (int, float, str, bool, type(None))
    assert all(isinstance(v, plain) for v in model.hparams.values()), dict(model.hparams)
    assert model.hparams["dropout"] == (0.0 if name == "cv" else 0.1)
    if name != "cv":
        assert model.hparams["hidden"] == 16  # the family's own options are saved too


@pytest.mark.parametrize("name", [*FAMILIES, "cv"])
def test_checkpoint_round_trip_weights_only(name, tmp_path):
    model = ConstantVelocity() if name == "cv" else make(name)
    trainer = tiny_trainer(tmp_path, fast_dev_run=True)
    trainer.fit(model, train_dataloaders=loader(1), val_dataloaders=loader(1))
    path = tmp_path / "member.ckpt"
    trainer.save_checkpoint(path)
    loaded = type(model).load_from_checkpoint(path, weights_only=True)
    batch = random_batch(3, seed=5)
    model.eval()
    loaded.eval()
    torch.testing.assert_close(loaded(batch).traj, model(batch).traj)
    assert dict(loaded.hparams) == dict(model.hparams)


@pytest.mark.parametrize("name", ["lapred", "pgp", "laformer", "cv"])
def test_config_instantiates_with_dropout_override(name):
    cfg = OmegaConf.load(CONFIG_DIR / f"{name}.yaml")
    assert cfg.name == name and int(cfg.max_epochs) >= 1
    model = hydra.utils.instantiate(cfg.module, dropout=0.1)
    assert isinstance(model, MemberModule)
    model.eval()
    out = model(random_batch(2, seed=6))
    assert out.traj.shape[1] == cfg.module.num_modes
    if name != "cv":
        assert model.dropout == 0.1
        assert any(isinstance(m, torch.nn.Dropout) for m in model.modules())


# -- family specifics --------------------------------------------------------


def test_lapred_sample_without_candidates_stays_finite():
    model = make("lapred")
    batch = random_batch(3, seed=7)
    batch.cand_mask[1] = False
    losses = model.losses(batch, model(batch))
    assert all(torch.isfinite(v) for v in losses.values())


def test_pgp_without_start_nodes_or_lanes_is_robust():
    model = make("pgp").eval()
    batch = random_batch(3, seed=8)
    batch.lane_is_start[:] = False  # every sample falls back to its nearest node
    out = model(batch)
    assert torch.isfinite(out.traj).all()
    torch.testing.assert_close(out.prob.sum(1), torch.ones(3))
    start = model._start_nodes(batch, 5, None)
    for b in range(3):  # the fallback start node belongs to the sample
        assert (batch.lanes_batch[start[b]] == b).all()


def test_pgp_policy_nll_matches_hand_computation():
    model = make("pgp")
    batch = random_batch(2, seed=9)
    out = model(batch)
    nll = model._policy_nll(batch, out)
    expected = 0.0
    for b in range(2):
        nodes = torch.nonzero((batch.lanes_batch == b) & (batch.lane_visit >= 0)).squeeze(1)
        nodes = nodes[batch.lane_visit[nodes].argsort()]
        for i, j in zip(nodes[:-1].tolist(), nodes[1:].tolist()):
            col = (out.edge_dest[i] == j).nonzero()[0, 0]
            expected -= float(out.edge_log_prob[i, col])
        expected -= float(out.edge_log_prob[nodes[-1], 0])  # goal at the last visited node
    assert math.isclose(float(nll), expected / 2, rel_tol=1e-5)


def test_pgp_untrained_decoder_keeps_the_current_speed_along_its_path():
    model = make("pgp").eval()
    last = model.decoder.net[-1]
    with torch.no_grad():  # zero residuals: speed stays v_now, no lateral offset
        last.weight.zero_()
        last.bias.zero_()
    batch = random_batch(2, seed=13)
    speed = batch.hist[:, -1, 2]
    # A left-turning arc of radius 30 m through the origin, heading +y there.
    angle = torch.linspace(-0.5, 2.5, 200)
    arc = torch.stack([30.0 * (angle.cos() - 1.0), 30.0 * angle.sin()], dim=-1)
    paths = arc.expand(2, 3, -1, -1)
    B, S, D = 2, 3, model.hparams["hidden"]
    traj = model._decode(
        batch,
        torch.zeros(B, D),
        torch.zeros(B, S, D),
        torch.randn(B, S, model.latent_dim),
        paths,
        torch.zeros(B, S, model.decoder.net[0].in_features - 2 * D - model.latent_dim - 15),
    )
    t = torch.arange(1, FUTURE_STEPS + 1) * 0.5
    centre = torch.tensor([-30.0, 0.0])
    radius = (traj - centre).norm(dim=-1)
    torch.testing.assert_close(radius, torch.full_like(radius, 30.0), rtol=0, atol=1e-3)
    travelled = 30.0 * torch.atan2(traj[..., 1], traj[..., 0] + 30.0)  # arclength from origin
    expected = (speed[:, None] * t).view(B, 1, -1).expand(B, S, -1)
    torch.testing.assert_close(travelled, expected, rtol=0, atol=1e-3)


def test_pgp_traversal_paths_follow_visited_nodes_in_order():
    from models.pgp import traversal_paths

    ys = torch.arange(20.0)
    node0 = torch.stack([torch.zeros(20), ys - 5.0], -1)  # along +y, 5 m behind to 14 m
    node1 = torch.stack([ys + 1.0, torch.full((20,), 14.0)], -1)  # then turning right
    lanes = torch.stack([node0, node1, node0 + 100.0])
    mask = torch.ones(3, 20, dtype=torch.bool)
    mask[1, 10:] = False  # node 1 ends after 10 poses
    visited = torch.tensor([[0, 1, -1], [1, -1, -1], [-1, -1, -1]])
    paths, ends = traversal_paths(lanes, mask, visited)
    assert paths.shape == (3, 60, 2)
    torch.testing.assert_close(paths[0, :20], node0)
    torch.testing.assert_close(paths[0, 20:30], node1[:10])
    # Past the real poses, the last segment goes on in 1 m steps.
    torch.testing.assert_close(paths[0, 30], torch.tensor([11.0, 14.0]))
    assert abs(float(ends[0]) - (19.0 + 1.0 + 9.0)) < 1e-4
    assert abs(float(ends[1]) - 9.0) < 1e-4
    # An empty traversal gets the straight path along the heading through the origin.
    assert float(ends[2]) == 0.0 and paths[2, :, 0].abs().max() == 0


def test_pgp_leader_is_nearest_agent_ahead_on_the_path():
    from models.paths import leader_along

    path = torch.stack([torch.zeros(50), torch.linspace(-10.0, 80.0, 50)], -1).expand(2, -1, -1)
    agents = torch.tensor(
        [
            [[0.5, 30.0], [0.0, -5.0], [6.0, 10.0], [0.0, 20.0]],  # 20 m ahead wins
            [[0.0, -5.0], [6.0, 10.0], [0.0, 20.0], [0.0, 40.0]],
        ]
    )
    valid = torch.tensor([[True, True, True, True], [True, True, False, True]])
    index, present = leader_along(path, agents, valid)
    assert index.tolist() == [3, 3] and present.tolist() == [True, True]
    _, present = leader_along(path, agents, torch.zeros_like(valid))
    assert present.tolist() == [False, False]


def test_out_edge_table_lists_each_nodes_successors():
    src, dst = torch.tensor([2, 0, 2, 1]), torch.tensor([3, 1, 0, 2])
    slot, table = out_edge_table(src, dst, 4)
    assert table.shape == (4, 3)
    assert sorted(table[2, 1:].tolist()) == [0, 3]
    assert table[0].tolist() == [-1, 1, -1] and table[3].tolist() == [-1, -1, -1]
    assert (table[src, slot] == dst).all()


def test_batched_kmeans_recovers_separated_clusters():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    labels = torch.arange(3).repeat(20)
    points = centres[labels] + 0.1 * torch.randn(60, 2, generator=g)
    points = torch.stack([points, points.flip(0)])  # two samples at once
    assign, size, found = batched_kmeans(points, 3, iters=5)
    assert size.tolist() == [[20, 20, 20], [20, 20, 20]]
    means = cluster_means(points, assign, 3)
    for b in range(2):
        for c in centres:
            assert (means[b] - c).norm(dim=-1).min() < 0.1
        torch.testing.assert_close(means[b], found[b])


def test_dense_by_batch_pads_in_order():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0])
    dense, mask = dense_by_batch(x, torch.tensor([1, 0, 1, 1]), 3)
    assert dense.tolist() == [[2.0, 0.0, 0.0], [1.0, 3.0, 4.0], [0.0, 0.0, 0.0]]
    assert mask.sum(1).tolist() == [1, 3, 0]


def test_laformer_without_refinement_outputs_first_stage():
    model = make("laformer", refine=False).eval()
    out = model(random_batch(3, seed=10))
    torch.testing.assert_close(out.traj, out.loc)
    assert (out.scale > 0).all()


def test_laformer_untrained_decoder_drives_at_constant_speed_along_each_route():
    # With the decoder's output layer at zero every mode keeps the current speed along
    # its route: the modes are speed profiles along lane paths, not free xy.
    model = make("laformer", refine=False).eval()
    torch.nn.init.zeros_(model.dec_out.weight)
    torch.nn.init.zeros_(model.dec_out.bias)
    batch = random_batch(3, seed=13)
    out = model(batch)
    speed = batch.hist[:, -1, 2]
    t = torch.arange(1, FUTURE_STEPS + 1) * 0.5
    for b in range(3):
        for c in torch.nonzero(out.usable[b]).flatten().tolist():
            expected = decode_along(out.paths[b, c], speed[b] * t, torch.zeros(FUTURE_STEPS))
            for j in range(model.modes_per_route):
                torch.testing.assert_close(out.pair_loc[b, c, j], expected, rtol=1e-4, atol=1e-3)
    assert not out.usable[~batch.cand_mask & (torch.arange(15) > 0)].any()


def test_laformer_vectors_on_paths_need_position_and_heading():
    path = torch.stack([torch.zeros(50), torch.linspace(-20.0, 80.0, 50)], -1)[None]
    centres = torch.tensor([[[0.5, 10.0], [0.0, 20.0], [0.0, 30.0], [3.5, 10.0], [0.0, 40.0]]])
    yaws = torch.tensor([[0.1, math.pi, math.pi / 2, 0.0, 0.0]])
    mask = torch.tensor([[True, True, True, True, False]])
    on, s = vectors_on_paths(path, centres, yaws, mask, radius=1.5)
    # Along it; heading the other way; crossing it; the next lane over; padding.
    assert on.tolist() == [[True, False, False, False, False]]
    assert abs(float(s[0, 0]) - 30.0) < 1.5  # arclength from the path's start at y = -20


def test_laformer_route_events_find_the_branching_junction_and_stop_line():
    y = torch.linspace(-20.0, 80.0, 50)
    straight = torch.stack([torch.zeros(50), y], -1)
    turn = torch.stack([torch.where(y > 30.0, -(y - 30.0), torch.zeros(50)), y.clamp(max=30.0)], -1)
    paths = straight[None]
    others = torch.stack([straight, turn])[None]
    others_mask = torch.tensor([[False, True]])  # itself (masked) and the turning route
    s = torch.tensor([[35.0, 65.0, 10.0]])  # arclengths from the start (target at 20)
    junction = torch.tensor([[False, True, True]])  # the one behind the target is ignored
    stop = torch.tensor([[True, False, False]])
    events = route_events(paths, others, others_mask, junction, s, stop, s, radius=1.5)
    assert events.shape == (1, EVENT_FEATURES)
    present, dist = events[0, ::2], events[0, 1::2] * 20.0
    assert present.tolist() == [1.0, 1.0, 1.0]
    assert 30.0 <= float(dist[0]) <= 34.0  # the routes part just after y = 30
    assert abs(float(dist[1]) - 45.0) < 1e-3 and abs(float(dist[2]) - 15.0) < 1e-3
    none = route_events(
        paths,
        others,
        torch.zeros(1, 2, dtype=torch.bool),
        junction,
        s,
        torch.zeros(1, 3, dtype=torch.bool),
        s,
        radius=1.5,
    )
    assert none[0, 0] == 0 and none[0, 4] == 0


def test_laformer_sample_without_candidates_decodes_straight_ahead():
    model = make("laformer")
    batch = random_batch(3, seed=7)
    batch.cand_mask[1] = False
    out = model(batch)
    assert out.usable[1].tolist() == [True] + [False] * 14
    assert out.traj[1, :, :, 0].abs().max() < 5.0  # the straight path is the y axis
    losses = model.losses(batch, out)
    assert all(torch.isfinite(v) for v in losses.values())


# -- constant velocity ---------------------------------------------------------


def test_constant_velocity_matches_hand_computation():
    model = ConstantVelocity()
    assert sum(p.numel() for p in model.parameters()) == 0
    batch = random_batch(3, seed=11)
    batch.hist[:, -1, 2] = torch.tensor([4.0, 0.0, float("nan")])
    out = model(batch)
    assert out.traj.shape == (3, 1, FUTURE_STEPS, 2)
    assert out.prob.tolist() == [[1.0], [1.0], [1.0]]
    t = torch.arange(1, 13) * 0.5
    torch.testing.assert_close(out.traj[0, 0], torch.stack([torch.zeros(12), 4.0 * t], -1))
    assert out.traj[1:].abs().max() == 0  # zero and NaN speed (devkit: NaN -> 0) stay put

    by_history = ConstantVelocity(speed_from="history")
    batch.hist[2, :, :2] = torch.tensor([[0, -4.0], [0, -3.0], [0, -2.0], [0, -1.0], [0, 0.0]])
    batch.hist_mask[2] = torch.tensor([True, True, True, False, True])  # gap of one step
    torch.testing.assert_close(by_history(batch).traj[2, 0, -1], torch.tensor([0.0, 12.0]))


def test_constant_velocity_validates_without_training(tmp_path):
    model = ConstantVelocity()
    trainer = tiny_trainer(tmp_path, fast_dev_run=True)
    trainer.fit(model, train_dataloaders=loader(), val_dataloaders=loader())
    assert "val/minADE_5" in trainer.callback_metrics
    traj, prob = model.predict_proposals(random_batch(2), passes=2)
    assert traj.shape == (2, 2, 1, FUTURE_STEPS, 2) and prob.shape == (2, 2, 1)


def test_bad_options_raise_model_error():
    with pytest.raises(ModelError, match="traversals_train"):
        PGPMember(num_modes=10, traversals_train=5)
    with pytest.raises(ModelError, match="one mode"):
        ConstantVelocity(num_modes=3)
    with pytest.raises(ModelError, match="speed_from"):
        ConstantVelocity(speed_from="magic")
    with pytest.raises(ModelError, match="passes"):
        make("lapred").predict_proposals(random_batch(2), passes=0)
