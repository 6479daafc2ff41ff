"""PGP at official scale (model.scale=official): the settings of nachiket92/PGP's
configs/pgp_gatx2_lvm_traversal.yml, built through the config as train.py builds it, and
one training step on a tiny-world batch."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir

import train  # noqa: F401 (registers the config schema that configs/train.yaml names)
from common.settings import build
from tests.helpers import REPO

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def official_config():
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        return compose("train", overrides=["seed=0", "model=pgp", "model.scale=official"])


def test_official_scale_has_the_official_settings():
    cfg = official_config()
    xy = cfg.model.module.xy
    assert (cfg.model.max_epochs, cfg.data.batch_size) == (100, 32)
    assert (xy.hidden, xy.num_modes, xy.lr, xy.weight_decay) == (32, 10, 1e-3, 0.01)
    assert (xy.schedule.kind, xy.schedule.step_epochs, xy.schedule.gamma) == ("step", 10, 0.5)
    t = xy.traversal
    assert (t.samples_train, t.samples_val, t.samples_eval) == (1000,) * 3
    assert (t.max_traversal, t.attention_heads, t.attention_width) == (15, 32, 128)
    assert (xy.head.latent_dim, xy.head.decoder_hidden) == (5, 128)
    assert (xy.modes.kmeans_iters, xy.modes.kmeans_stride) == (20, 3)
    encoder = xy.encoder
    assert (encoder.gat_layers, encoder.graph_attention, encoder.embedding) == (2, "pgp", 16)
    assert encoder.lane_stride == 1  # the node GRU reads every pose
    assert (xy.loss.w_modes, xy.loss.w_policy) == (1.0, 0.5)


def test_official_member_takes_one_training_step_on_cpu(tiny_datamodule):
    cfg = official_config()
    torch.manual_seed(0)
    model = build(cfg.model.module, "model.module", dropout=cfg.variant.dropout)
    # [target 32, attention 128, z 5] -> 128, as PGP's encoding_size 160 + lv_dim 5.
    assert model.decoder.hidden.in_features == 165
    batch = next(iter(tiny_datamodule.train_dataloader()))
    optimiser = torch.optim.AdamW(model.parameters(), lr=float(cfg.model.module.xy.lr))
    model.train()
    out = model(batch)
    assert out.traj.shape == (batch.size, 10, 12, 2)
    loss = model.losses(batch, out)["loss"]
    optimiser.zero_grad()
    loss.backward()
    assert torch.isfinite(loss)
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
    optimiser.step()
