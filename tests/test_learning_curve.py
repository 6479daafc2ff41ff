"""python -m experiments.learning_curve: one member per epoch count, scored from its files."""

from __future__ import annotations

import json

import torch
import yaml

from data.targets import read_targets
from ensemble.proposals import load_proposals
from metrics import min_ade, min_fde, miss_rate
from tests.helpers import run_cli

# The demo's training settings, except validation on every batch: the tiny world's train_val
# has two batches, fewer than a quarter can name.
TRAIN = '["trainer=demo","data.num_workers=0","trainer.enable_progress_bar=false","trainer.limit_val_batches=1.0"]'


def curve(root, world, *overrides):
    return run_cli(
        "-m",
        "experiments.learning_curve",
        "model=lapred",
        f"paths.root={root}",
        f"data.dataroot={world}",
        f"data.cache_root={root / 'cache'}",
        "data.preprocess_workers=1",
        "data.batch_size=16",
        "data.progress=false",
        f"train={TRAIN}",
        *overrides,
    )


def test_rows_are_the_scores_of_the_members_it_trained_and_reuses(tmp_path, tiny_world):
    done = curve(tmp_path, tiny_world, "epochs=[2,1]")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "learning_curve: lapred epochs=1 (1/2)" in done.stdout
    folder = tmp_path / "results" / "learning_curve-lapred"
    results = json.loads((folder / "results.json").read_text())
    assert [row["epochs"] for row in results["rows"]] == [1, 2]
    for row in results["rows"]:
        member = tmp_path / "curves" / "lapred" / "xy" / "seed=0" / f"epochs={row['epochs']}"
        record = yaml.safe_load((member / "member.yaml").read_text())
        assert record["config"]["model"]["max_epochs"] == row["epochs"]
        assert record["config"]["trainer"]["check_val_every_n_epoch"] == row["epochs"]
        assert row["fit_seconds"] == record["fit_seconds"]
        assert row["checkpoint_sha256"] == record["checkpoint_sha256"]
        targets = read_targets(tmp_path / "cache" / record["data_hash"] / "val" / "targets.npz")
        proposals = load_proposals(member / "proposals" / "val.npz", targets.tokens)
        pred = torch.from_numpy(proposals.traj[:, 0]).double()
        prob = torch.from_numpy(proposals.prob[:, 0]).double()
        gt = torch.from_numpy(targets.gt).double()
        assert row["minADE_5"] == float(min_ade(pred, prob, gt, 5).mean())
        assert row["MR_5"] == float(miss_rate(pred, prob, gt, 5).mean())
        assert row["minFDE_1"] == float(min_fde(pred, prob, gt, 1).mean())
        assert (
            row["agents"] == len(targets.tokens)
            and not (member / "proposals" / "train_val.npz").exists()
        )
    two_epochs = results["rows"][1]
    assert two_epochs["minADE_5"] != results["rows"][0]["minADE_5"]  # two members, not one
    table = (folder / "table.md").read_text()
    assert table == results["markdown"]
    assert f"| 2 | {two_epochs['minADE_5']:.3f} | {two_epochs['MR_5']:.3f} |" in table

    member = tmp_path / "curves" / "lapred" / "xy" / "seed=0" / "epochs=2" / "member.yaml"
    stamp = member.stat().st_mtime_ns
    again = curve(tmp_path, tiny_world, "epochs=[2]")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "skipping" in again.stdout and member.stat().st_mtime_ns == stamp  # reused
    rows = json.loads((folder / "results.json").read_text())["rows"]
    assert len(rows) == 1 and rows[0]["minADE_5"] == two_epochs["minADE_5"]
    assert not list((tmp_path / "results").glob(".*tmp*"))


def test_bad_settings_are_one_line_before_any_training(tmp_path):
    for override, expected in (("epochs=[0]", "must be >= 1"), ("epochs=[]", "trains nothing")):
        done = run_cli("-m", "experiments.learning_curve", f"paths.root={tmp_path}", override)
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert done.returncode == 2 and len(lines) == 1 and expected in lines[0], done.stderr
    assert not (tmp_path / "curves").exists() and not (tmp_path / "worlds").exists()
