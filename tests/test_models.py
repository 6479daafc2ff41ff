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

from common.errors import MbrmError
from data.batch import FUTURE_STEPS
from models.constant_velocity import ConstantVelocity
from models.errors import ModelError, NonFiniteLossError
from models.laformer.decoder_path import RouteGRUDecoder
from models.laformer.decoder_xy import LaplaceGRUDecoder
from models.laformer.member import LAformerMember
from models.lapred.decoder_path import LanePathDecoder
from models.lapred.decoder_xy import ModeDecoder, constant_velocity
from models.lapred.member import LaPredMember
from models.layers import batched_kmeans, cluster_means
from models.member import DECODERS, MemberModule
from models.pgp.aggregator import TraversalAttention, out_edge_table, start_nodes, traverse
from models.pgp.decoder_path import PathDecoder
from models.pgp.decoder_xy import LVMDecoder
from models.pgp.losses import policy_nll
from models.pgp.member import PGPMember
from models.pgp.modes import ward_ranks
from tests.fixtures.batch import random_batch

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "model"

# Small sizes keep every test in seconds; defaults are exercised by the config test.
# Every family with its own xy decoder (the default) and with the lane-path ablation.
BUDGETS = dict(samples_train=16, samples_val=16, samples_eval=24)
SMALL = {
    "lapred": (LaPredMember, dict(hidden=16)),
    "pgp": (PGPMember, dict(hidden=16, traversal=BUDGETS)),
    "laformer": (LAformerMember, dict(hidden=16)),
    "lapred-path": (LaPredMember, dict(decoder="path", hidden=16)),
    "pgp-path": (
        PGPMember,
        dict(decoder="path", hidden=16, traversal=BUDGETS, modes=dict(kmeans_iters=3)),
    ),
    "laformer-path": (LAformerMember, dict(decoder="path", hidden=16)),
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


def plain(value) -> bool:
    """A number, string, bool or None, or a dict of such (a settings group)."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and plain(v) for k, v in value.items())
    return isinstance(value, int | float | str | bool | type(None))


@pytest.mark.parametrize("name", [*FAMILIES, "cv"])
def test_hyperparameters_are_plain_values(name):
    model = ConstantVelocity() if name == "cv" else make(name, dropout=0.1)
    assert all(plain(v) for v in model.hparams.values()), dict(model.hparams)
    assert model.hparams["dropout"] == (0.0 if name == "cv" else 0.1)
    if name != "cv":
        assert model.hparams["hidden"] == 16  # the family's own options are saved too
        # Every settings group is saved complete (defaults included), not as given.
        assert model.hparams["loss"] and model.hparams["encoder"]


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


def model_config(name: str):
    """configs/model/<name>.yaml as composed under ``model`` (its interpolations need that)."""
    from common.scale import register

    register()  # the ${by_scale:DEMO,OFFICIAL} resolver
    return OmegaConf.create({"model": OmegaConf.load(CONFIG_DIR / f"{name}.yaml")}).model


@pytest.mark.parametrize(
    ("name", "decoder", "cls", "part"),
    [
        ("lapred", "xy", LaPredMember, ModeDecoder),
        ("lapred", "path", LaPredMember, LanePathDecoder),
        ("pgp", "xy", PGPMember, LVMDecoder),
        ("pgp", "path", PGPMember, PathDecoder),
        ("laformer", "xy", LAformerMember, LaplaceGRUDecoder),
        ("laformer", "path", LAformerMember, RouteGRUDecoder),
        ("cv", "cv", ConstantVelocity, None),
    ],
)
def test_config_instantiates_each_decoder_with_dropout_override(name, decoder, cls, part):
    """One member class per family; the decoder choice is a choice of parts."""
    cfg = model_config(name)
    assert cfg.name == name and cfg.decoder == ("cv" if name == "cv" else "xy")
    cfg.decoder = decoder
    assert int(cfg.max_epochs) >= 1  # resolves per decoder
    model = hydra.utils.instantiate(cfg.module, dropout=0.1)
    assert type(model) is cls
    if part is not None:
        assert type(model.decoder) is part
    model.eval()
    out = model(random_batch(2, seed=6))
    if name != "cv":
        assert out.traj.shape[1] == cfg.module[decoder].num_modes == 10
        assert model.hparams["decoder"] == decoder and model.dropout == 0.1
        assert any(isinstance(m, torch.nn.Dropout) for m in model.modules())


@pytest.mark.parametrize("name", ["lapred", "pgp", "laformer"])
def test_unknown_decoder_is_one_line_naming_the_valid_ones(name):
    cfg = model_config(name)
    cfg.decoder = "nosuch"
    build = hydra.utils.get_method(cfg.module._target_)
    with pytest.raises(ModelError) as caught:
        build(decoder="nosuch", xy=cfg.module.xy, path=cfg.module.path)
    message = str(caught.value)
    assert "\n" not in message and "'nosuch'" in message
    assert all(decoder in message for decoder in DECODERS)
    with pytest.raises(ModelError) as direct:  # the member class itself says the same
        SMALL[name][0](decoder="nosuch")
    assert str(direct.value) == message


# -- the families' own xy decoders ------------------------------------------------------


@pytest.mark.parametrize("name", ["lapred", "lapred-path"])
def test_lapred_sample_without_candidates_stays_finite(name):
    model = make(name)
    batch = random_batch(3, seed=7)
    batch.cand_mask[1] = False
    losses = model.losses(batch, model(batch))
    assert all(torch.isfinite(v) for v in losses.values())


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


def test_lapred_untrained_heads_predict_the_constant_velocity_rollout():
    """LaPred's heads regress residuals around the constant-velocity rollout: with the
    heads' output layer at zero every mode is that rollout."""
    model = make("lapred").eval()
    with torch.no_grad():
        model.decoder.heads.w2.zero_()
        model.decoder.heads.b2.zero_()
    batch = random_batch(3, seed=12)
    out = model(batch)
    expected = constant_velocity(batch).unsqueeze(1).expand_as(out.traj)
    torch.testing.assert_close(out.traj, expected)
    speed = batch.hist[:, -1, 2]
    torch.testing.assert_close(out.traj[:, 0, -1, 1], speed * 6.0)


def test_lapred_losses_follow_lapred():
    """Regression on the mode with the closest endpoint; classification on the mode with
    the least squared error; off-lane only when a mode is further from the labelled lane
    than the ground truth."""
    model = make("lapred")
    batch = random_batch(4, seed=14)
    out = model(batch)
    gt = batch.gt
    traj = gt.unsqueeze(1).repeat(1, 10, 1, 1)
    traj[:, 1:] += 3.0  # every mode but 0 is 3 m off in x and y
    out.traj = traj.requires_grad_()
    terms = model.losses(batch, out)
    assert float(terms["regression"].detach()) == 0.0
    assert float(terms["offlane"].detach()) == 0.0
    # The labelled lane is the ground truth's own polyline: modes 2 m beside it are off it.
    rows = torch.arange(4)
    lane = torch.cat([gt, gt[:, -1:].expand(-1, batch.cand.shape[2] - FUTURE_STEPS, -1)], 1)
    batch.cand[rows, batch.cand_label] = lane
    batch.cand_mask[rows, batch.cand_label] = True
    out.traj = (gt.unsqueeze(1) + torch.full_like(traj, 2.0)).requires_grad_()
    assert float(model.losses(batch, out)["offlane"]) > 2.0


def test_pgp_decodes_1000_samples_into_10_clusters_by_default():
    model = PGPMember(hidden=8).eval()
    assert model.hparams.traversal["samples_eval"] == 1000 and model.hparams.head["latent_dim"] == 5
    seen = {}
    original = model.decoder.out.forward

    def spy(x):
        seen["rows"] = x.shape[0]
        return original(x)

    model.decoder.out.forward = spy
    out = model(random_batch(2, seed=15))
    assert seen["rows"] == 2 * 1000 and out.traj.shape == (2, 10, FUTURE_STEPS, 2)
    # Ranked by PGP's Ward ranking: probabilities 1 / rank, normalised, descending.
    ranks = 1.0 / torch.arange(1, 11, dtype=torch.float32)
    torch.testing.assert_close(out.prob, (ranks / ranks.sum()).expand(2, -1))
    sized = PGPMember(hidden=8, modes=dict(probabilities="size")).eval()(random_batch(2, seed=15))
    assert (sized.prob[:, :-1] >= sized.prob[:, 1:]).all()


def test_pgp_without_start_nodes_or_lanes_is_robust():
    model = make("pgp").eval()
    batch = random_batch(3, seed=8)
    batch.lane_is_start[:] = False  # every sample falls back to its nearest node
    out = model(batch)
    assert torch.isfinite(out.traj).all()
    torch.testing.assert_close(out.prob.sum(1), torch.ones(3))
    start = start_nodes(batch, 5, None)
    for b in range(3):  # the fallback start node belongs to the sample
        assert (batch.lanes_batch[start[b]] == b).all()


def test_pgp_policy_nll_matches_hand_computation():
    model = make("pgp")
    batch = random_batch(2, seed=9)
    out = model(batch)
    nll = policy_nll(batch, out.edge_log_prob, out.edge_dest)
    expected = 0.0
    for b in range(2):
        nodes = torch.nonzero((batch.lanes_batch == b) & (batch.lane_visit >= 0)).squeeze(1)
        nodes = nodes[batch.lane_visit[nodes].argsort()]
        for i, j in zip(nodes[:-1].tolist(), nodes[1:].tolist()):
            col = (out.edge_dest[i] == j).nonzero()[0, 0]
            expected -= float(out.edge_log_prob[i, col])
        expected -= float(out.edge_log_prob[nodes[-1], 0])  # goal at the last visited node
    assert math.isclose(float(nll), expected / 2, rel_tol=1e-5)


def test_pgp_ward_ranks_merge_the_closest_small_clusters_first():
    # Two tight pairs far apart and one loner: the smaller of the closest pair is last.
    centres = torch.tensor([[[0.0], [1.0], [100.0], [101.5], [50.0]]])
    size = torch.tensor([[10, 3, 8, 9, 1]])
    ranks = ward_ranks(size, centres)
    assert sorted(ranks[0].tolist()) == [1, 2, 3, 4, 5]
    assert ranks[0, 1] == 5  # (0, 1) merge first (Ward 10*3/13 * 1); 1 is the smaller
    assert ranks[0, 2] == 4  # then (2, 3): 8*9/17 * 1.5


def test_pgp_traversal_keys_identify_distinct_traversals():
    g = torch.Generator().manual_seed(0)
    src = torch.tensor([0, 0, 1, 2, 3, 3])
    dst = torch.tensor([1, 2, 3, 3, 4, 0])
    _, dest = out_edge_table(src, dst, 5)
    log_prob = torch.log_softmax(torch.randn(5, dest.shape[1], generator=g), -1)
    log_prob = log_prob.masked_fill((dest < 0) & (torch.arange(dest.shape[1]) > 0), -1e9)
    start = torch.zeros(2, 300, dtype=torch.long)
    start[1] = 2
    visited, key = traverse(start, log_prob, dest, 4, g)
    flat, keys = visited.flatten(0, 1), key.flatten()
    for k in keys.unique():
        same = flat[keys == k]
        assert (same == same[0]).all()  # one key, one traversal
    assert len(keys.unique()) == len(torch.unique(flat, dim=0))
    step = dest[visited[..., :-1].clamp(min=0)]  # consecutive nodes are graph edges
    nxt = visited[..., 1:]
    ok = (nxt < 0) | (step == nxt.unsqueeze(-1)).any(-1)
    assert ok.all()


def test_pgp_traversal_attention_equals_attention_over_the_traversal():
    torch.manual_seed(1)
    attention = TraversalAttention(8, 4, 0.0)
    nodes, target = torch.randn(6, 8), torch.randn(2, 8)
    node_owner = torch.tensor([0, 1, 0, 1, 1, 1])  # nodes 0 and 2 are sample 0's
    visited = torch.tensor([[0, 2, -1, -1], [3, 4, 5, 1], [-1, -1, -1, -1]])
    owner = torch.tensor([0, 1, 1])
    out = attention(nodes, target, visited, owner, node_owner)
    for u in range(2):
        idx = visited[u][visited[u] >= 0]
        along = nodes[idx] + attention.position.weight[: len(idx)]
        score = attention.k(along) @ attention.q(target[owner[u]]) / 8**0.5
        expected = torch.softmax(score, 0) @ attention.v(along)
        torch.testing.assert_close(out[u], expected)
    assert out[2].abs().max() == 0  # an empty traversal has no context


def test_pgp_decoder_is_an_mlp_on_target_context_and_z():
    """The factorised first layer equals PGP's MLP on the concatenation [target, context, z]."""
    model = make("pgp")
    target, context = torch.randn(2, 16), torch.randn(5, 16)
    inverse, z = torch.tensor([0, 4, 4, 1, 2, 3]), torch.randn(6, 5)
    joint = torch.cat([target.repeat_interleave(3, 0), context[inverse], z], dim=-1)
    decoder = model.decoder
    expected = decoder.out(torch.nn.functional.leaky_relu(decoder.hidden(joint))) * 10.0
    torch.testing.assert_close(decoder.decode(target, context, inverse, z), expected)


def test_laformer_lane_agreement_reads_the_dense_score_of_the_nearest_vector():
    batch = random_batch(1, seed=17)
    keep = torch.ones(batch.vec.shape[0], dtype=torch.bool)
    centres = batch.vec[:, :, :2].mean(1)
    V = centres.shape[0]
    log_prob = torch.log_softmax(torch.randn(1, FUTURE_STEPS, V), -1)
    traj = centres[torch.arange(FUTURE_STEPS) % V].view(1, 1, FUTURE_STEPS, 2)  # on vectors
    features = LaplaceGRUDecoder.lane_agreement(
        batch, keep, traj, log_prob, torch.ones(1, V, dtype=torch.bool)
    )
    expected = log_prob[0, torch.arange(FUTURE_STEPS), torch.arange(FUTURE_STEPS) % V]
    torch.testing.assert_close(features[0, 0, :FUTURE_STEPS], expected.clamp(min=-10) / 5)
    assert features[0, 0, FUTURE_STEPS:].abs().max() < 1e-5  # distance 0: on the vector


def test_laformer_dense_lane_scores_are_per_step_distributions():
    model = make("laformer").eval()
    batch = random_batch(3, seed=16)
    out = model(batch)
    prob = out.lane_log_prob.exp()  # [B, T, V]
    assert prob.shape[:2] == (3, FUTURE_STEPS)
    torch.testing.assert_close(prob.sum(-1), torch.ones(3, FUTURE_STEPS))
    assert (prob * ~out.lane_mask.unsqueeze(1)).max() < 1e-6  # padding gets nothing
    assert (out.scale > 0).all()


def test_laformer_without_refinement_outputs_the_first_stage():
    model = make("laformer", head=dict(refine=False)).eval()
    out = model(random_batch(3, seed=10))
    torch.testing.assert_close(out.traj, out.loc)
    refined = make("laformer").eval()
    out = refined(random_batch(3, seed=10))
    assert not torch.allclose(out.traj, out.loc)  # the second stage moves the modes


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


def test_bad_options_are_one_line_naming_the_setting():
    for options, where in [
        (dict(traversal=dict(samples_train=5)), "model.module.xy.traversal.samples_train"),
        (dict(modes=dict(probabilities="magic")), "model.module.xy.modes.probabilities"),
        (dict(decoder="path", traversal=dict(samples_train=5)), "model.module.path.traversal"),
        (dict(head=dict(latent_dim=0)), "model.module.xy.head.latent_dim"),
        (dict(loss=dict(w_nosuch=1.0)), "model.module.xy.loss.w_nosuch"),
        (dict(nosuch=dict(a=1)), "model.module.xy.nosuch"),
        (dict(decoder="path", aggregator="mbrm"), "model.aggregator='mbrm'"),
    ]:
        with pytest.raises(MbrmError) as caught:
            PGPMember(num_modes=10, **options)
        message = str(caught.value)
        assert where in message and "\n" not in message, message
    with pytest.raises(ModelError, match="one mode"):
        ConstantVelocity(num_modes=3)
    with pytest.raises(ModelError, match="speed_from"):
        ConstantVelocity(speed_from="magic")
    with pytest.raises(ModelError, match="passes"):
        make("lapred").predict_proposals(random_batch(2), passes=0)


def test_pgp_mbrm_aggregator_turns_the_same_samples_into_modes():
    """aggregator=mbrm: inference-time switch; modes come from the MBRM solver on the
    decoded samples (uniform weights), probabilities are cell masses summing to one."""
    torch.manual_seed(0)
    kmeans = PGPMember(
        num_modes=4, traversal=dict(samples_eval=60, samples_val=60, samples_train=8)
    )
    mbrm = PGPMember(
        num_modes=4, traversal=dict(samples_eval=60, samples_val=60), aggregator="mbrm"
    )
    mbrm.load_state_dict(kmeans.state_dict())
    batch = random_batch(batch_size=3)
    out = mbrm.eval()(batch)
    assert out.traj.shape == (3, 4, FUTURE_STEPS, 2)
    assert torch.allclose(out.prob.sum(1), torch.ones(3), atol=1e-5)
    assert bool((out.prob[:, :-1] >= out.prob[:, 1:] - 1e-7).all())  # most probable first
    reference = kmeans.eval()(batch)
    assert not torch.allclose(out.traj, reference.traj)  # another aggregator, other modes
    mbrm.train()
    assert mbrm(batch).traj.shape == (3, 4, FUTURE_STEPS, 2)  # training keeps k-means


def test_pgp_unknown_aggregator_names_the_valid_ones():
    with pytest.raises(ModelError, match=r"model.aggregator='nosuch'.*kmeans, mbrm"):
        PGPMember(aggregator="nosuch")


# -- the composed structure ------------------------------------------------------


@pytest.mark.parametrize("name", FAMILIES)
def test_forward_leaves_no_state_on_the_member(name):
    """Everything the loss reads comes back in the output; nothing stays on the modules."""
    model = make(name)
    before = {id(m): set(vars(m)) for m in model.modules()}
    for mode in (model.train, model.eval):
        mode()
        out = model(random_batch(3, seed=18))
        model.losses(random_batch(3, seed=18), out) if model.training else None
    assert {id(m): set(vars(m)) for m in model.modules()} == before


def test_no_constructor_in_models_takes_more_than_12_parameters():
    import importlib
    import inspect
    import pkgutil

    import models

    wide = []
    for info in pkgutil.walk_packages(models.__path__, "models."):
        module = importlib.import_module(info.name)
        for name, cls in vars(module).items():
            if inspect.isclass(cls) and cls.__module__ == info.name:
                count = len(inspect.signature(cls.__init__).parameters) - 1  # self
                if count > 12:
                    wide.append(f"{info.name}.{name}: {count}")
    assert wide == []
