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

from data.batch import FUTURE_STEPS, random_batch
from models.base import MemberModule
from models.baselines import ConstantVelocity
from models.errors import ModelError, NonFiniteLossError
from models.laformer import LAformerMember
from models.lapred import LaPredMember
from models.layers import batched_kmeans, cluster_means, dense_by_batch
from models.pgp import PGPMember, out_edge_table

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
    assert (out.prob >= 0).all()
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


@pytest.mark.parametrize("name", FAMILIES)
def test_cv_anchor_shifts_outputs_by_the_constant_velocity_prior(name):
    batch = random_batch(3, seed=12)
    anchored, plain = make(name, cv_anchor=True).eval(), make(name, cv_anchor=False).eval()
    plain.load_state_dict(anchored.state_dict())
    if name == "pgp":  # clustering sees shifted samples; compare the cluster-free decoder
        target = torch.zeros(3, 16)
        context, z = torch.zeros(3, 2, 16), torch.zeros(3, 2, plain.latent_dim)
        shift = anchored._decode(batch, target, context, z) - plain._decode(
            batch, target, context, z
        )
        shift = shift.view(3, 2, FUTURE_STEPS, 2)[:, 0]
    elif name == "laformer":  # the refiner sees the anchored first stage: compare that
        shift = (anchored(batch).loc - plain(batch).loc)[:, 0]
    else:
        shift = (anchored(batch).traj - plain(batch).traj)[:, 0]
    speed = batch.hist[:, -1, 2:3]
    t = torch.arange(1, FUTURE_STEPS + 1) * 0.5
    torch.testing.assert_close(shift[..., 1], speed * t, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(shift[..., 0], torch.zeros(3, FUTURE_STEPS), rtol=0, atol=1e-4)
