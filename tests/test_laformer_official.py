"""The official-scale LAformer member (model.scale=official: the official repository's
widths, heads, lane self-attention, batch and optimiser) builds through the config as
train.py builds it and takes one training step on CPU."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from common.settings import build

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def official_config(tmp_path):
    import train  # noqa: F401 (registers the schema configs/train.yaml names)

    overrides = ["model=laformer", "model.scale=official", "seed=0", f"paths.root={tmp_path}"]
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("train", overrides=overrides)


def test_official_scale_settings_are_the_official_repositorys(tmp_path):
    cfg = official_config(tmp_path)
    xy = cfg.model.module.xy
    assert (xy.hidden, xy.num_modes, xy.lr, xy.aggregator.topk) == (64, 10, 1e-3, 4)
    assert (xy.encoder.heads, xy.encoder.layers, xy.aggregator.heads) == (8, 1, 32)
    assert xy.encoder.lane_self_attention and xy.aggregator.lane_self_attention
    assert (xy.schedule.kind, xy.schedule.step_epochs, xy.schedule.gamma) == ("step", 10, 0.5)
    assert (cfg.model.max_epochs, cfg.data.batch_size) == (100, 32)


def test_official_scale_member_takes_a_training_step(tmp_path, tiny_datamodule):
    cfg = official_config(tmp_path)
    torch.manual_seed(0)
    model = build(cfg.model.module, "model.module", dropout=cfg.variant.dropout).train()
    assert model.hparams.hidden == 64
    assert model.encoder.agent_to_lane[0].self_attn.heads == 8
    batch = next(iter(tiny_datamodule.train_dataloader()))
    optimiser = torch.optim.Adam(model.parameters(), lr=model.hparams.lr)
    losses = model.losses(batch, model(batch))
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().max() > 0 for g in grads)
    before = [p.detach().clone() for p in model.parameters()]
    optimiser.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters(), strict=True))
