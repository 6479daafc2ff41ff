"""The ensemble as one in-memory predictor (ensemble.predictor, predict.py).

Tiny members are trained once per module (1 epoch on the tiny world): a LaPred, a PGP (its
sampling is seeded per batch) and an MC-dropout LaPred (P > 1 passes), so every kind of
randomness a member has is covered by the equality checks.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

import evaluate
import predict
from common.entry import error_line
from common.errors import MbrmError
from data.targets import load_targets
from ensemble.pool import pool
from ensemble.predictor import EnsemblePredictor
from ensemble.proposals import load_proposals
from metrics.submission import write_submission
from tests.conftest import TINY_DATA, TINY_MEMBERS
from tests.helpers import REPO, run_cli

pytestmark = pytest.mark.usefixtures("one_torch_thread")

DATA = list(TINY_DATA)
MEMBERS = list(TINY_MEMBERS)
ENSEMBLE = {
    "name": "tiny",
    "members": [{"model": m, "variant": v, "seeds": [0]} for m, v in MEMBERS],
}
ENSEMBLE_OVERRIDES = [
    "ensemble.name=tiny",
    "ensemble.members=[{model:lapred,seeds:[0]},{model:pgp,seeds:[0]},"
    "{model:lapred,variant:dropout,seeds:[0]}]",
]


def _compose(name: str, root, *overrides: str):
    data = DATA if name != "evaluate" else []  # evaluate.py reads proposal files, not data
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        return compose(name, overrides=[f"paths.root={root}", *data, *overrides])


@pytest.fixture(scope="module")
def root(trained_root):
    return trained_root


@pytest.fixture(scope="module")
def datamodule(root):
    import hydra

    return hydra.utils.instantiate(_compose("predict", root, "out=x.json").data)


def test_selections_equal_evaluate_from_proposal_files(root, datamodule):
    """Same members, sampler and seed: the predictor's pooled set and selections equal what
    evaluate.py computes from the members' proposal files."""
    predictor = EnsemblePredictor.from_ensemble(
        ENSEMBLE, root, "mbrm", 5, data_hash=datamodule.cache_hash, return_pooled=True
    )
    outs = [predictor(batch) for batch in datamodule.predict_dataloader("val")]
    tokens = [t for o in outs for t in o.tokens]
    traj = torch.cat([o.selection.traj for o in outs])
    prob = torch.cat([o.selection.prob for o in outs])

    files = [
        load_proposals(root / "members" / m / v / "seed=0" / "proposals" / "val.npz")
        for m, v in MEMBERS
    ]
    pooled = pool(files)
    assert pooled.tokens == tokens
    torch.testing.assert_close(torch.cat([o.pooled.traj for o in outs]), pooled.traj)
    torch.testing.assert_close(torch.cat([o.pooled.weight for o in outs]), pooled.weight)

    origin = torch.from_numpy(load_targets(root, datamodule.cache_hash, "val").origin)
    centred = pooled.shifted(origin)
    torch.manual_seed(0)
    expected = predictor.sampler(centred.traj, centred.weight, 5)
    torch.testing.assert_close(traj, expected.traj + origin[:, None, None], rtol=0, atol=1e-4)
    torch.testing.assert_close(prob, expected.prob, rtol=0, atol=1e-6)
    assert set(outs[0].timings_ms) == {"members", "pool", "sampler"}


def test_predict_py_equals_evaluate_submission(root, tmp_path, capsys):
    """predict.py's submission equals evaluate.py's submission=true (same sampler), with a
    prediction file pooled after the trained members (weight 2) in both; predict.py reports
    the submission's metrics."""
    member = load_proposals(
        root / "members" / "pgp" / "deterministic" / "seed=0" / "proposals" / "val.npz"
    )
    copy = root / "files" / "val" / "pgp_copy.json"
    write_submission(copy, member.tokens, member.traj[:, 0], member.prob[:, 0])
    mixed = [
        ENSEMBLE_OVERRIDES[0],
        ENSEMBLE_OVERRIDES[1][:-1]
        + ",{submission:'files/{split}/pgp_copy.json',name:pgp_copy,weight:2.0}]",
    ]
    out = tmp_path / "sub.json"
    predict.predict(_compose("predict", root, f"out={out}", *mixed))
    report = capsys.readouterr().out
    assert "| k | minADE | minFDE | MR | brier_minADE | brier_minFDE |" in report
    ks = [line.split(" | ")[0] for line in report.splitlines() if line.startswith("| ")]
    assert ks == ["| k", "| 1", "| 5", "| 10"]
    evaluate.run(
        _compose(
            "evaluate",
            root,
            *mixed,
            "submission=true",
            "samplers=[topk]",
            "member_weights.fit=false",
            "figure1.enabled=false",
            "oracle=false",
            "offroad=false",
            "name=tiny-submission",
        )
    )
    ours = {(e["instance"], e["sample"]): e for e in json.loads(out.read_text())}
    theirs = json.loads((root / "results" / "tiny-submission" / "submission.json").read_text())
    assert len(ours) == len(theirs) > 0
    members = json.loads((root / "results" / "tiny-submission" / "results.json").read_text())
    assert [m.get("name") for m in members["members"]] == [None, None, None, "pgp_copy"]
    for entry in theirs:
        mine = ours[(entry["instance"], entry["sample"])]
        np.testing.assert_allclose(mine["prediction"], entry["prediction"], atol=1e-4)
        np.testing.assert_allclose(mine["probabilities"], entry["probabilities"], atol=1e-6)


@pytest.mark.slow  # three Lightning processes: about a minute on two cores
def test_ddp_two_cpu_processes_give_the_same_submission(root, tmp_path):
    one, two = tmp_path / "one.json", tmp_path / "two.json"
    common = [f"paths.root={root}", *DATA, *ENSEMBLE_OVERRIDES, "trainer.enable_progress_bar=false"]
    done = run_cli("predict.py", *common, f"out={one}")
    assert done.returncode == 0, done.stderr[-3000:]
    done = run_cli(
        "predict.py",
        *common,
        f"out={two}",
        "trainer=ddp",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(one.read_text()) == json.loads(two.read_text())


def test_one_scene_through_the_devkit(root, datamodule):
    """predict_scene reads a token with the cache's feature code: the same record as the
    cache holds, and k global trajectories with descending probabilities."""
    from data.scene_reader import SceneReader

    dataset = datamodule.dataset("val")
    cached = dataset.record(3)
    reader = SceneReader(datamodule.dataroot, datamodule.version, datamodule.settings)
    fresh = reader.record(cached["token"])
    assert fresh.keys() == cached.keys()
    for key, value in cached.items():
        np.testing.assert_array_equal(np.asarray(fresh[key]), np.asarray(value), err_msg=key)

    predictor = EnsemblePredictor.from_ensemble(ENSEMBLE, root, "mbrm", 6)
    instance, sample = cached["token"].split("_")
    out = predictor.predict_scene(datamodule.dataroot, instance, sample)
    assert out.tokens == [cached["token"]]
    assert out.selection.traj.shape == (1, 6, 12, 2)
    prob = out.selection.prob[0]
    assert torch.all(prob[:-1] >= prob[1:]) and float(prob.sum()) == pytest.approx(1.0)
    # Global coordinates: the first step is near the target's current position.
    start = torch.as_tensor(cached["pose"][:2], dtype=torch.float32)
    assert float((out.selection.traj[0, :, 0] - start).norm(dim=-1).min()) < 10.0


def test_members_load_lazily_weights_only_on_the_predictors_device(root):
    predictor = EnsemblePredictor.from_ensemble(ENSEMBLE, root, "topk", 5)
    assert len(predictor.members) == 0
    predictor.load_members()
    assert len(predictor.members) == 3
    assert all(p.device == predictor.device for m in predictor.members for p in m.parameters())
    hparams = dict(predictor.hparams)
    assert all(
        isinstance(v, str | int | float | bool | list | dict | type(None)) for v in hparams.values()
    )


# -- bad input: one line each, nothing written ------------------------------------------------
def _member_copy(root, tmp_path, edit):
    """A root holding a copy of the LaPred member, its member.yaml edited by ``edit``."""
    other = tmp_path / "root"
    src = root / "members" / "lapred" / "deterministic" / "seed=0"
    dst = other / "members" / "lapred" / "deterministic" / "seed=0"
    shutil.copytree(src, dst)
    shutil.copytree(root / "cache", other / "cache")
    shutil.copytree(root / "worlds", other / "worlds")
    record = yaml.safe_load((dst / "member.yaml").read_text())
    edit(record)
    (dst / "member.yaml").write_text(yaml.safe_dump(record))
    return other


ONE_LAPRED = ["ensemble.name=one", "ensemble.members=[{model:lapred,seeds:[0]}]"]


def _fails(root, out, *overrides) -> str:
    cfg = _compose("predict", root, f"out={out}", *overrides)
    with pytest.raises(MbrmError) as caught:
        predict.predict(cfg)
    line = error_line(caught.value)
    assert line is not None and "\n" not in line
    assert not out.exists()
    return line


def test_missing_member(root, tmp_path):
    line = _fails(
        root, tmp_path / "s.json", "ensemble.name=x", "ensemble.members=[{model:pgp,seeds:[7]}]"
    )
    assert "pgp/deterministic/seed=7" in line and "train.py model=pgp" in line


def test_member_of_another_data_hash(root, tmp_path):
    other = _member_copy(root, tmp_path, lambda r: r.update(data_hash="0123456789abcdef"))
    line = _fails(other, tmp_path / "s.json", *ONE_LAPRED)
    assert "0123456789abcdef" in line and "retrain" in line


def test_stale_checkpoint(root, tmp_path):
    other = _member_copy(root, tmp_path, lambda r: r.update(checkpoint_sha256="f" * 64))
    assert "stale" in _fails(other, tmp_path / "s.json", *ONE_LAPRED)


def test_k_larger_than_the_pooled_proposals(root, tmp_path):
    line = _fails(root, tmp_path / "s.json", *ONE_LAPRED, "k=11")
    assert "k = 11" in line and "10 pooled proposals" in line


def test_token_not_in_the_dataroot(root, tmp_path):
    line = _fails(root, tmp_path / "s.json", *ONE_LAPRED, "tokens=[nosuchinstance_nosuchsample]")
    assert "nosuchinstance_nosuchsample" in line and "dataroot" in line


def test_unknown_sampler_from_the_command_line(root, tmp_path):
    out = tmp_path / "s.json"
    done = run_cli("predict.py", f"paths.root={root}", *DATA, "sampler=nosuch", f"out={out}")
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "nosuch" in lines[0] and "mbrm" in lines[0], done.stderr
    assert not out.exists()
