"""model.scale (demo or official settings side by side) and the learning-rate schedules."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_dir

import train  # registers the config schema that configs/train.yaml names
from common.errors import SettingError
from models.member import ScheduleSettings
from models.settings import plain
from tests.helpers import REPO, run_cli


def composed(*overrides: str):
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        return compose("train", overrides=["seed=0", *overrides])


def test_by_scale_picks_the_value_of_the_chosen_scale(tmp_path):
    (tmp_path / "m.yaml").write_text("scale: demo\nwidth: ${by_scale:32,128}\n")
    from omegaconf import OmegaConf

    node = OmegaConf.load(tmp_path / "m.yaml")
    assert node.width == 32
    node.scale = "official"
    assert node.width == 128
    node.scale = "huge"
    with pytest.raises(Exception, match="is not a scale: use one of demo, official"):
        _ = node.width


@pytest.mark.parametrize("family", ["lapred", "pgp", "laformer"])
def test_the_training_batch_follows_the_scale_and_the_command_line_wins(family):
    demo = composed(f"model={family}")
    official = composed(f"model={family}", "model.scale=official")
    assert demo.data.batch_size == demo.model.batch_size
    assert official.data.batch_size == official.model.batch_size
    assert (
        composed(f"model={family}", "model.scale=official", "data.batch_size=7").data.batch_size
        == 7
    )
    train.check_config(official)


def test_an_unknown_scale_is_one_line_naming_the_scales(tmp_path):
    with pytest.raises(SettingError, match=r"model.scale='huge' is not a scale"):
        train.check_config(composed("model=pgp", "model.scale=huge"))
    result = run_cli(
        "train.py", "model=pgp", "seed=0", "model.scale=huge", f"paths.root={tmp_path}"
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "train.py: error: model.scale='huge' is not a scale: use one of demo, official (demo: "
        "the CPU demo's settings, official: the official repository's)"
    ]
    assert not (tmp_path / "members").exists()  # refused before any member folder


class FakeTrainer:
    estimated_stepping_batches = 10


def learning_rates(schedule: dict, steps: int, epoch_steps: int = 1) -> list[float]:
    """The rate seen at each optimiser step, stepping the scheduler as Lightning does."""
    from models.lapred import member as lapred

    model = lapred.build(decoder="xy", xy={"lr": 1.0, "schedule": schedule})
    model._trainer = FakeTrainer()
    config = model.configure_optimizers()
    optimizer = config["optimizer"] if isinstance(config, dict) else config
    scheduler = config["lr_scheduler"]["scheduler"] if isinstance(config, dict) else None
    per_step = isinstance(config, dict) and config["lr_scheduler"].get("interval") == "step"
    rates = []
    for step in range(steps):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        if scheduler is not None and (per_step or (step + 1) % epoch_steps == 0):
            scheduler.step()
    return rates


def test_step_schedule_halves_the_rate_every_step_epochs():
    rates = learning_rates({"kind": "step", "step_epochs": 2, "gamma": 0.5}, steps=6)
    assert rates == pytest.approx([1.0, 1.0, 0.5, 0.5, 0.25, 0.25])


def test_cosine_decays_to_its_floor_at_the_last_step():
    rates = learning_rates({"kind": "cosine", "eta_min_ratio": 0.0}, steps=11)
    assert rates[0] == pytest.approx(1.0)
    assert rates[5] == pytest.approx(0.5)  # halfway of T_max = 10 steps
    assert rates[10] == pytest.approx(0.0, abs=1e-12)
    assert learning_rates({"kind": "cosine"}, steps=11)[10] == pytest.approx(0.05)


def test_constant_schedule_keeps_the_rate():
    assert learning_rates({"kind": "constant"}, steps=4) == [1.0] * 4


def test_a_bad_schedule_is_refused_by_name():
    from common.errors import ModelError
    from models.lapred import member as lapred

    with pytest.raises((SettingError, ModelError), match=r"model.module.xy.schedule.kind"):
        lapred.build(decoder="xy", xy={"schedule": {"kind": "warmup"}})
    assert plain(ScheduleSettings())["kind"] == "cosine"  # the default keeps old members' rates
