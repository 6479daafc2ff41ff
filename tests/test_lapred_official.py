"""LaPred at official scale (model.scale=official): the member train.py builds from the
config has the official sizes and schedule (bdokim/LaPred, Lapred_original.py) and takes
one finite training step on a tiny-world batch on CPU."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir

import train  # registers the config schema that configs/train.yaml names
from common.settings import build
from data.batch import CANDIDATE_POINTS
from tests.helpers import REPO
from tests.test_lapred_official_code import lane_points_read

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def composed(scale: str):
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        return compose("train", overrides=["seed=0", "model=lapred", f"model.scale={scale}"])


def composed_module(scale: str):
    """The member as train.py builds it from the composed config."""
    cfg = composed(scale)
    train.check_config(cfg)
    torch.manual_seed(0)
    return build(cfg.model.module, "model.module", dropout=cfg.variant.dropout)


def test_the_official_scale_is_the_official_config():
    cfg = composed("official")
    assert cfg.model.max_epochs == 31 and cfg.data.batch_size == 512
    model = composed_module("official")
    h = model.hparams
    assert (h.hidden, h.num_modes, h.lr, h.weight_decay) == (128, 10, 1e-3, 0.0)
    assert h.schedule["kind"] == "step"
    assert (h.schedule["step_epochs"], h.schedule["gamma"]) == (30, 0.1)  # 1e-3 -> 1e-4 at 30
    conv = model.encoder.lane_enc.conv
    assert (conv.kernel_size, conv.stride) == ((3,), (1,))  # the LSTM reads all 50 points
    assert model.encoder.lane_enc.lstm.hidden_size == 128


def test_the_official_member_takes_one_finite_training_step(tiny_datamodule):
    model = composed_module("official").train()
    batch = next(iter(tiny_datamodule.train_dataloader()))
    config = model.configure_optimizers()
    optimizer = config["optimizer"] if isinstance(config, dict) else config
    before = [p.detach().clone() for p in model.parameters()]
    losses = model.losses(batch, model(batch))
    assert all(torch.isfinite(v) for v in losses.values())
    optimizer.zero_grad()
    losses["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    optimizer.step()
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))


@pytest.mark.parametrize("scale", ["demo", "official"])
def test_the_configured_lane_convs_read_every_point(scale):
    assert lane_points_read(composed_module(scale).encoder) == list(range(CANDIDATE_POINTS))
