"""train.py: one command, one member; skip, resume, proposals, bad input."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

import train  # registers the config schema that configs/train.yaml names
from common.errors import UsageError
from ensemble.proposals import load_proposals
from tests.helpers import REPO, run_cli

FAST = [
    "data.synthetic.preset=tiny",
    "data.num_workers=0",
    "data.preprocess_workers=1",
    "data.batch_size=16",
    "data.progress=false",
    "trainer.enable_progress_bar=false",
    "trainer.log_every_n_steps=1",
    "model.max_epochs=1",
]


def compose_train(root, *overrides: str):
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        return compose("train", overrides=[f"paths.root={root}", *FAST, *overrides])


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("train-root")


def _train(root, *overrides):
    return train.train_member(compose_train(root, *overrides))


@pytest.mark.parametrize("family", ["lapred", "pgp", "laformer", "cv"])
def test_member_is_written_with_proposals(root, family):
    member = _train(root, f"model={family}", "seed=0")
    assert member == root / "members" / family / "deterministic" / "seed=0"
    info = yaml.safe_load((member / "member.yaml").read_text())
    decoder = "cv" if family == "cv" else "xy"  # each family's own decoder by default
    member_class = {
        "lapred": "models.lapred.member.LaPredMember",
        "pgp": "models.pgp.member.PGPMember",
        "laformer": "models.laformer.member.LAformerMember",
        "cv": "models.constant_velocity.ConstantVelocity",
    }[family]
    assert info["member"] == {
        "model": family,
        "decoder": decoder,
        "class": member_class,
        "variant": "deterministic",
        "seed": 0,
    }
    assert len(info["data_hash"]) >= 8 and info["checkpoint_sha256"]
    for name in ("best.ckpt", "last.ckpt"):
        assert (member / "checkpoints" / name).exists()
    assert any((member / "tb").rglob("events.out.tfevents.*"))
    for split in ("val", "train_val"):
        proposals = load_proposals(member / "proposals" / f"{split}.npz")
        A, P, N = proposals.prob.shape
        assert P == 1 and N == (1 if family == "cv" else 10)
        assert proposals.traj.shape == (A, P, N, 12, 2)
        np.testing.assert_allclose(proposals.prob.sum(-1), 1.0, atol=1e-5)
        assert proposals.meta["data_hash"] == info["data_hash"]
        # Global coordinates: proposals start near each target's global position.
        targets = np.load(
            root / "cache" / info["data_hash"] / split / "targets.npz", allow_pickle=False
        )
        assert list(targets["tokens"]) == list(proposals.tokens)
        first = proposals.traj[:, 0, :, 0]  # first future step of every mode
        distance = np.linalg.norm(first - targets["pose"][:, None, :2], axis=-1)
        assert np.median(distance) < 15.0


def test_cv_member_matches_devkit_constant_velocity(root):
    """The cv member through datamodule + train.py equals the devkit's ConstantVelocityHeading."""
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper
    from nuscenes.prediction.models.physics import ConstantVelocityHeading

    member = _train(root, "model=cv", "seed=0")
    proposals = load_proposals(member / "proposals" / "val.npz")
    info = yaml.safe_load((member / "member.yaml").read_text())
    dataroot = info["config"]["data"]["dataroot"]
    helper = PredictHelper(NuScenes("v1.0-trainval", dataroot=dataroot, verbose=False))
    baseline = ConstantVelocityHeading(sec_from_now=6, helper=helper)
    errors = []
    for token, traj in zip(proposals.tokens[:20], proposals.traj[:20], strict=True):
        expected = baseline(token).prediction[0]
        errors.append(np.abs(traj[0, 0] - expected).max())
    # Annotation noise enters the velocity estimate identically; only float32 rounding remains.
    assert max(errors) < 0.05


def test_path_ablation_is_a_member_of_its_own_that_says_so(tmp_path):
    member = _train(tmp_path, "model=laformer", "model.decoder=path", "seed=0")
    info = yaml.safe_load((member / "member.yaml").read_text())
    assert info["member"]["decoder"] == "path"
    assert info["config"]["model"]["decoder"] == "path"
    proposals = load_proposals(member / "proposals" / "val.npz")
    assert proposals.traj.shape[2:] == (10, 12, 2)
    checkpoint = torch.load(member / "checkpoints" / "best.ckpt", weights_only=True)
    assert checkpoint["hyper_parameters"]["decoder"] == "path"
    # The same member with the default decoder is another config, not silently reused.
    from common.errors import UsageError

    with pytest.raises(UsageError, match="model.decoder"):
        _train(tmp_path, "model=laformer", "seed=0")


def test_unknown_decoder_is_one_line_naming_the_valid_ones_and_writes_nothing(tmp_path):
    result = run_cli(
        "train.py", f"paths.root={tmp_path}", "model=pgp", "model.decoder=nosuch", "seed=0"
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "'nosuch'" in lines[0] and "xy" in lines[0] and "path" in lines[0]
    assert not (tmp_path / "members").exists() and not (tmp_path / "cache").exists()
    assert not (tmp_path / "worlds").exists()


def test_complete_member_is_skipped(root, capsys):
    member = _train(root, "model=lapred", "seed=0")
    stamp = (member / "member.yaml").stat().st_mtime_ns
    _train(root, "model=lapred", "seed=0")
    assert "skipping" in capsys.readouterr().out
    assert (member / "member.yaml").stat().st_mtime_ns == stamp


def test_member_trained_with_another_config_is_refused_not_reused(tmp_path):
    member = _train(tmp_path, "model=cv", "seed=0")
    stamp = (member / "member.yaml").stat().st_mtime_ns
    with pytest.raises(UsageError, match=r"another config \(model.max_epochs differ\)"):
        _train(tmp_path, "model=cv", "seed=0", "model.max_epochs=2")
    assert (member / "member.yaml").stat().st_mtime_ns == stamp  # nothing lost
    with pytest.raises(UsageError, match="bad trainer setting"):  # force, but a bad start
        _train(tmp_path, "model=cv", "seed=0", "force=true", "trainer.devices=abc")
    assert (member / "member.yaml").stat().st_mtime_ns == stamp  # the old member is kept
    _train(tmp_path, "model=cv", "seed=0", "model.max_epochs=2", "force=true")
    assert (member / "member.yaml").stat().st_mtime_ns != stamp


def test_same_seed_same_member(tmp_path):
    a = _train(tmp_path / "a", "model=lapred", "seed=5")
    b = _train(tmp_path / "b", "model=lapred", "seed=5")
    pa = load_proposals(a / "proposals" / "val.npz")
    pb = load_proposals(b / "proposals" / "val.npz")
    np.testing.assert_array_equal(pa.traj, pb.traj)
    np.testing.assert_array_equal(pa.prob, pb.prob)


def test_dropout_variant_writes_distinct_passes(root):
    member = _train(root, "model=lapred", "variant=dropout", "seed=0")
    assert member.parts[-2] == "dropout"
    proposals = load_proposals(member / "proposals" / "val.npz")
    assert proposals.prob.shape[1] == 3 and proposals.meta["passes"] == 3
    assert not np.allclose(proposals.traj[:, 0], proposals.traj[:, 1])


def test_killed_run_resumes_to_the_same_result(tmp_path, tiny_world, capsys):
    """SIGKILL mid-epoch, rerun: resumes from last.ckpt and ends like an uninterrupted run.
    PGP: its training forward draws traversals from the global RNG, so the resumed epoch
    must see the same draws (Lightning makes a resumed run's first loader before the
    epoch's reseed, later ones after it). Only the killed run needs a process of its own;
    the three runs share one world and cache."""
    common = [
        *FAST[:-1],
        f"data.dataroot={tiny_world}",
        f"data.cache_root={tmp_path / 'cache'}",
        "model=pgp",
        "seed=1",
        "model.max_epochs=3",
    ]

    def in_process(root):
        with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
            return train.train_member(compose("train", overrides=[f"paths.root={root}", *common]))

    clean = in_process(tmp_path / "clean")
    kill = "extra_callbacks=[{_target_: tests.helpers.KillMidEpoch, epoch: 2, batch: 1}]"
    killed = run_cli("train.py", f"paths.root={tmp_path / 'killed'}", *common, kill)
    assert killed.returncode != 0
    member = tmp_path / "killed" / "members" / "pgp" / "deterministic" / "seed=1"
    last = torch.load(member / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu")
    assert last["epoch"] == 1  # the last finished epoch, whether or not it was the best
    (before,) = [v["fit_seconds"] for k, v in last["callbacks"].items() if "Throughput" in k]
    assert not (member / "member.yaml").exists()  # not mistaken for complete
    capsys.readouterr()
    assert in_process(tmp_path / "killed") == member
    assert "resuming" in capsys.readouterr().out
    a = yaml.safe_load((clean / "member.yaml").read_text())
    b = yaml.safe_load((member / "member.yaml").read_text())
    assert a["last_val_metrics"] and a["last_val_metrics"] == pytest.approx(
        b["last_val_metrics"], abs=1e-6
    )
    assert b["fit_seconds"] > before > 0  # the whole fit, the killed run's epochs included


def test_checkpoints_load_without_pickle(root):
    member = root / "members" / "lapred" / "deterministic" / "seed=0"
    _train(root, "model=lapred", "seed=0")
    checkpoint = torch.load(
        member / "checkpoints" / "best.ckpt", weights_only=True, map_location="cpu"
    )
    assert isinstance(checkpoint["hyper_parameters"], dict)


@pytest.mark.parametrize(
    "args, expected",
    [
        (["model=lapred"], "seed is required"),
        (["model=transformer9000", "seed=0"], "lapred"),
        (["model=lapred", "variant=bayesian", "seed=0"], "dropout"),
        (["model=lapred", "seed=-1"], "seed=-1 must be >= 0"),
        (["model=lapred", "seed=0", "data.batch_size=0"], "data.batch_size=0 must be >= 1"),
    ],
)
def test_bad_arguments_get_one_clear_line(tmp_path, args, expected):
    result = run_cli("train.py", f"paths.root={tmp_path}", *args)
    assert result.returncode == 2
    assert expected in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "members").exists()  # refused before any work


@pytest.mark.parametrize(
    "override, expected",
    [
        ("data.num_workers=-1", "data.num_workers=-1 must be >= 0"),
        ("data.flip_prob=1.5", "data.flip_prob=1.5 must be >= 0 and <= 1"),
        ("data.sample.lane_resolution=0", "data.sample.lane_resolution=0 must be > 0"),
        ("variant.passes=0", "variant.passes=0 must be >= 1"),
        ("model.module.xy.num_modes=0", "model.module.xy.num_modes=0 must be >= 1"),
        ("threads=0", "threads=0 must be >= 1"),
        ("trainer.log_every_n_steps=0", "trainer.log_every_n_steps=0 must be >= 1"),
        ("predict_splits=[val,test]", "'test' is not one of train, train_val, val"),
    ],
)
def test_settings_out_of_range_are_refused_by_name(tmp_path, override, expected):
    """Range checks on the composed config, in process (the CLI prints the same line)."""
    with pytest.raises(UsageError, match=re.escape(expected)):
        _train(tmp_path, "model=lapred", "seed=0", override)
    assert not (tmp_path / "members").exists()


@pytest.mark.slow
def test_ddp_two_cpu_processes(tmp_path):
    """trainer=ddp on CPU: two gloo processes train one member; rank 0 writes it."""
    result = run_cli(
        "train.py",
        f"paths.root={tmp_path}",
        "model=lapred",
        "seed=0",
        *FAST,
        "trainer=ddp",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
        "trainer.deterministic=true",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    member = tmp_path / "members" / "lapred" / "deterministic" / "seed=0"
    assert (member / "member.yaml").exists()
    assert load_proposals(member / "proposals" / "val.npz").traj.shape[-1] == 2


@pytest.mark.slow
def test_multirun_through_the_submitit_launcher(tmp_path):
    """The SLURM path without a cluster: the same hydra-submitit-launcher plugin with its
    local executor runs one job per member (`make test-slurm` installs the plugin)."""
    pytest.importorskip(
        "hydra_plugins.hydra_submitit_launcher",
        reason="optional plugin not installed: pip install -r requirements-slurm.txt",
    )
    result = run_cli(
        "train.py",
        "-m",
        "hydra/launcher=submitit_local",
        "hydra.launcher.timeout_min=10",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        f"paths.root={tmp_path}",
        "model=cv",
        "seed=0,1",
        *FAST,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    for seed in (0, 1):
        member = tmp_path / "members" / "cv" / "deterministic" / f"seed={seed}"
        assert load_proposals(member / "proposals" / "val.npz").traj.shape[-1] == 2
    assert list((tmp_path / "sweep" / ".submitit").glob("*/*_result.pkl"))  # submitit ran them


def test_progress_off_a_terminal_is_a_few_lines(root, capsys):
    """Under pytest stderr is no terminal: Lightning's bar gives way to LogLines (a line per
    epoch and at most one per LOG_INTERVAL_S); the proposal bars draw a few times each."""
    _train(root, "model=cv", "seed=7", "trainer.enable_progress_bar=true")
    captured = capsys.readouterr()
    lines = [line for line in captured.out.splitlines() if line.startswith("epoch ")]
    assert lines and lines[-1].startswith("epoch 1/1: done")
    assert (captured.out + captured.err).count("\r") <= 8  # 2 splits: draw, close, clear


def test_tqdm_bars_are_throttled_off_a_terminal():
    import io

    from common.progress import LOG_INTERVAL_S, progress_bar

    stream = io.StringIO()  # not a terminal
    with progress_bar(range(10_000), file=stream) as bar:
        assert bar.mininterval == LOG_INTERVAL_S
        for _ in bar:
            pass
    assert stream.getvalue().count("\r") <= 3  # first draw, (maybe one refresh), the last


def test_demo_trains_every_member_once_in_two_lanes(tmp_path):
    import demo

    lanes = demo.member_lanes(tmp_path, 4, "path")
    assert len(lanes) == 2
    dropout = demo.dropout_lanes(tmp_path, "path")
    members = [
        tuple(o for o in m if o.split("=")[0] in ("model", "seed", "variant"))
        for m in [*lanes[0], *lanes[1], *dropout[0], *dropout[1]]
    ]
    assert len(members) == len(set(members)) == 1 + 12 + 3  # cv, 4 seeds x 3 families, dropout
    for lane in [*lanes, *dropout]:
        for overrides in lane:
            assert f"paths.root={tmp_path}" in overrides and "data.num_workers=0" in overrides
            assert ("model.decoder=path" in overrides) != ("model=cv" in overrides)
    assert abs(len(lanes[0]) - len(lanes[1])) <= 1
    assert {m[2] for m in members[-3:]} == {"variant=dropout"}
