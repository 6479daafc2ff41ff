"""experiments.diversity on fabricated proposals whose answers are known by construction."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ensemble.proposals import save_proposals
from experiments.diversity import build_report, chamfer_ade, main, pearson

AGENTS, T, N = 60, 12, 10


def _write_targets(root, gt):
    folder = root / "cache" / "fakehash" / "val"
    folder.mkdir(parents=True)
    np.savez(
        folder / "targets.npz",
        tokens=np.array([f"i{a}_s{a}" for a in range(len(gt))]),
        gt=gt,
        pose=np.zeros((len(gt), 3)),
        map_name=np.array(["boston-seaport"] * len(gt)),
    )


def _write_member(root, family, seed, modes):
    A = modes.shape[0]
    prob = np.full((A, 1, modes.shape[1]), 1.0 / modes.shape[1], dtype=np.float32)
    prob[:, 0, 0] += 0.05  # mode 0 first, the rest in the devkit's tie order
    prob /= prob.sum(-1, keepdims=True)
    meta = {
        "model": family,
        "variant": "deterministic",
        "seed": seed,
        "passes": 1,
        "data_hash": "fakehash",
        "checkpoint_sha256": "0" * 64,
        "split": "val",
        "created": "fabricated",
    }
    path = root / "members" / family / "deterministic" / f"seed={seed}" / "proposals" / "val.npz"
    save_proposals(path, [f"i{a}_s{a}" for a in range(A)], modes[:, None], prob, meta)


@pytest.fixture
def world(tmp_path):
    """Two families. Every mode of a member is the ground truth shifted sideways by the
    family's per-agent error (plus a little seed noise), so seeds of one family err on the
    same agents and the two families on different ones; lapred is better on 2/3 of them."""
    rng = np.random.default_rng(0)
    t = np.arange(1, T + 1) * 0.5
    gt = np.stack([np.zeros((AGENTS, T)), 8.0 * t[None].repeat(AGENTS, 0)], -1).astype(np.float32)
    _write_targets(tmp_path, gt)
    lapred_error = np.where(np.arange(AGENTS) % 3 == 0, 3.0, 1.0)
    pgp_error = np.where(np.arange(AGENTS) % 3 == 0, 1.0, 2.0) + rng.uniform(0, 0.5, AGENTS)
    spread = np.linspace(-0.5, 0.5, N)  # modes fan out around the family's offset
    for family, error, side in (("lapred", lapred_error, 1.0), ("pgp", pgp_error, -1.0)):
        for seed in range(3):
            offset = side * (error[:, None] + spread[None]) + rng.normal(0, 0.02, (AGENTS, 1))
            modes = gt[:, None].repeat(N, 1).copy()
            modes[..., 0] += offset[:, :, None]
            _write_member(tmp_path, family, seed, modes.astype(np.float32))
    return tmp_path


def test_pearson_and_chamfer_helpers():
    x = np.arange(10.0)
    assert pearson(x, 2 * x + 1) == pytest.approx(1.0)
    assert pearson(x, -x) == pytest.approx(-1.0)
    a = np.zeros((1, 2, T, 2))
    b = np.zeros((1, 1, T, 2))
    b[..., 0] = 3.0
    a[0, 1, :, 0] = 3.0  # a = {0, 3 m}, b = {3 m}: a -> b: (3 + 0) / 2, b -> a: 0
    assert chamfer_ade(a, b)[0] == pytest.approx(0.5 * (1.5 + 0.0))


def test_families_differ_more_than_seeds(world):
    report = build_report(world, "val")
    assert report["agents"] == AGENTS and len(report["members"]) == 6
    corr, cham = report["correlation"], report["chamfer"]
    assert corr["within"] > 0.95 and corr["across"] < 0.0  # opposite error patterns
    assert corr["across_minus_within"] < -0.9
    # Seeds of one family propose nearly the same modes; families sit on opposite sides.
    assert cham["within"] < 0.2 and cham["across"] > 2.0
    assert cham["across_over_within"] > 10
    assert report["best_on_average"] == "lapred"
    # pgp is best exactly on every third agent.
    assert report["share_other_family_best"] == pytest.approx(1 / 3, abs=1e-9)
    assert report["share_best"]["pgp"] == pytest.approx(1 / 3, abs=1e-9)
    pair = report["pairs"][0]
    assert pair["a"] == "lapred/seed=0" and pair["same_family"]


def test_cli_writes_results_and_table_atomically(world, capsys):
    main(["--root", str(world)])
    out = world / "results" / "diversity"
    report = json.loads((out / "results.json").read_text())
    assert report["name"] == "diversity" and report["best_on_average"] == "lapred"
    assert "across families" in (out / "table.md").read_text()
    assert "Pearson correlation" in capsys.readouterr().out
    main(["--root", str(world)])  # replaces the folder, leaves no temp ones
    assert sorted(p.name for p in (world / "results").iterdir()) == ["diversity"]


def test_cli_without_two_families_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exited:
        main(["--root", str(tmp_path)])
    assert exited.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fewer than two families" in err[0] and "train.py" in err[0]
    assert not (tmp_path / "results").exists()
