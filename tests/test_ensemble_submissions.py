"""Prediction files (the nuScenes challenge format) as ensemble members (ensemble.submissions)
and the selector benchmark on them (evaluate.py experiment=selectors).

The devkit's own baseline_model_inference.py writes cv_preds.json and oracle_preds.json on
the tiny world; loaded as members, this project's metrics on them equal the devkit's
compute_metrics on the same files, and so do the selector benchmark's rows of each file.
The rest runs on fabricated members and targets.
(Every bad file's one-line error: tests/test_bad_inputs.py, the sub-* cases.)
"""

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import evaluate
import metrics
from common.errors import EnsembleError, PredictionFileError
from data.targets import load_targets
from ensemble.members import MemberSpec, load_members, resolve_members
from ensemble.pool import pool
from ensemble.prediction_files import read_prediction_file
from ensemble.submissions import (
    SubmissionSpec,
    entry_weights,
    file_specs,
    kept_tokens,
    load_submissions,
    resolve_ensemble,
    restrict,
)
from metrics.submission import write_submission
from tests.fixtures.ensemble import fabricate_world, member_proposals

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "ensemble"


@dataclass
class DevkitFiles:
    """The devkit's baseline_model_inference.py on the tiny world's val split, and what the
    devkit's compute_metrics says of each file."""

    folder: Path
    tokens: list[str]
    map_names: list[str]
    origin: np.ndarray  # [A, 2] the targets' current positions
    gt: torch.Tensor  # [A, T, 2] global, float64, as the devkit reads it
    expected: dict  # file stem -> devkit_eval.flatten(compute_metrics(...))


@pytest.fixture(scope="module")
def devkit_files(tiny_world, tmp_path_factory) -> DevkitFiles:
    from nuscenes.eval.prediction import baseline_model_inference
    from nuscenes.eval.prediction import metrics as devkit_metrics_module
    from nuscenes.eval.prediction.compute_metrics import compute_metrics
    from nuscenes.map_expansion.map_api import NuScenesMap

    from data.devkit import split_tokens
    from metrics import devkit_eval

    helper = devkit_eval.make_helper(tiny_world)
    tokens = split_tokens(tiny_world, "val")
    map_names = [helper.get_map_name_from_sample_token(t.split("_")[1]) for t in tokens]
    out = tmp_path_factory.mktemp("devkit")
    with pytest.MonkeyPatch.context() as patch:
        # The devkit's OffRoadRate rasterises all four official canvases (~3 GB) when a
        # config is built: the script's config (it reads only the horizon from it) gets no
        # map, ours only the map the world uses; nothing else about the devkit changes.
        patch.setattr(devkit_metrics_module, "load_all_maps", lambda h: {})
        baseline_model_inference.main("v1.0-trainval", str(tiny_world), "val", str(out))
        patch.setattr(
            devkit_metrics_module,
            "load_all_maps",
            lambda h: {m: NuScenesMap(str(tiny_world), m) for m in set(map_names)},
        )
        config = devkit_eval.load_config(helper)
        expected = {
            name: devkit_eval.flatten(
                compute_metrics(json.loads((out / f"{name}.json").read_text()), helper, config),
                config,
            )
            for name in ("cv_preds", "oracle_preds")
        }
    origin = np.array(
        [helper.get_sample_annotation(*t.split("_"))["translation"][:2] for t in tokens]
    )
    gt = torch.from_numpy(
        np.stack(
            [helper.get_future_for_agent(*t.split("_"), 6, in_agent_frame=False) for t in tokens]
        )
    )
    return DevkitFiles(out, tokens, map_names, origin, gt, expected)


def test_devkit_baseline_files_are_members_with_the_devkits_metrics(devkit_files, tiny_world):
    files, tokens = devkit_files, devkit_files.tokens
    specs = [
        SubmissionSpec(files.folder / "cv_preds.json", "devkit_cv"),
        SubmissionSpec(files.folder / "oracle_preds.json", "devkit_oracle"),
    ]
    loaded = load_submissions(specs, tokens, files.origin, "val")
    assert loaded.tokens == tokens and loaded.dropped == 0
    for spec, member in zip(specs, loaded.members):
        assert member.proposals.passes == 1 and member.proposals.meta["name"] == spec.name
        expected = files.expected[spec.path.stem]
        pred = torch.from_numpy(member.proposals.traj[:, 0])
        prob = torch.from_numpy(member.proposals.prob[:, 0])
        assert pred.shape[1] == 1  # the physics baselines predict one mode; k = 1, 5, 10 agree
        for k in (1, 5, 10):
            got = {
                "MinADEK": metrics.min_ade(pred, prob, files.gt, k).mean().item(),
                "MinFDEK": metrics.min_fde(pred, prob, files.gt, k).mean().item(),
                "MissRateTopK_2": metrics.miss_rate(pred, prob, files.gt, k).mean().item(),
            }
            for name, value in got.items():
                assert value == pytest.approx(expected[name][k], abs=1e-6), (spec.name, name, k)
        offroad = metrics.offroad_rate(pred, files.map_names, tiny_world).mean().item()
        assert offroad == pytest.approx(expected["OffRoadRate"], abs=1e-6)
    assert files.expected["oracle_preds"]["MinADEK"][1] < files.expected["cv_preds"]["MinADEK"][1]
    # Pooled: two members, one mode each, weight 1/2 each.
    pooled = loaded.pooled()
    assert pooled.traj.shape == (len(tokens), 2, 12, 2)
    torch.testing.assert_close(pooled.weight, torch.full((len(tokens), 2), 0.5))
    torch.testing.assert_close(
        pooled.traj[:, 1], torch.from_numpy(loaded.members[1].proposals.traj[:, 0, 0]).float()
    )


def selectors_cfg(root: Path, world: Path, *overrides: str):
    with initialize_config_dir(str(evaluate.CONFIG_DIR), version_base="1.3"):
        return compose(
            "evaluate",
            [f"paths.root={root}", "experiment=selectors", f"data.dataroot={world}", *overrides],
        )


def test_selectors_on_the_devkits_own_baseline_files(devkit_files, tiny_world, tmp_path, capsys):
    """experiment=selectors on cv_preds.json + oracle_preds.json alone: every sampler at
    every k, and each file as submitted with the devkit's compute_metrics on that file."""
    pool = [str(devkit_files.folder / f"{n}.json") for n in ("cv_preds", "oracle_preds")]
    cfg = selectors_cfg(tmp_path, tiny_world, f"pool=[{','.join(pool)}]", "k=[1,2]")
    final = evaluate.run(cfg)
    assert final == tmp_path / "results" / "selectors"
    results = json.loads((final / "results.json").read_text())
    tokens = devkit_files.tokens
    assert results["files"] == ["cv_preds", "oracle_preds"] and results["dropped"] == 0
    assert results["agents"] == len(tokens) and results["proposals"] == 2
    by = {(r["method"], r["ensemble"], r["k"]): r for r in results["rows"]}
    samplers = list(cfg.samplers)
    assert {"nms_mtr", "fusion", "mbrm", "mbrm_paper", "uniform"} <= set(samplers)
    for k in (1, 2):
        for name in samplers:
            r = by[(name, "pool", k)]
            assert r["files"] == ["cv_preds", "oracle_preds"] and r["ms"] > 0
            assert r["minADE"] <= r["brier_minADE"] and r["minFDE"] <= r["brier_minFDE"]
            assert 0 <= r["MR"] <= 1
        for name in ("cv_preds", "oracle_preds"):  # one mode: k = 1, 2 (and 5) agree
            mine, theirs = by[("as submitted", name, k)], devkit_files.expected[name]
            assert mine["minADE"] == pytest.approx(theirs["MinADEK"][1], abs=1e-6)
            assert mine["minFDE"] == pytest.approx(theirs["MinFDEK"][1], abs=1e-6)
            assert mine["MR"] == pytest.approx(theirs["MissRateTopK_2"][5], abs=1e-6)
    # No data cache of the tiny world under this root: its targets were read through the devkit.
    built = list((tmp_path / "cache").glob("*/targets/val/targets.npz"))
    assert len(built) == 1 and "read through the devkit" in capsys.readouterr().out
    assert results["markdown"].startswith("Pool: 2 prediction files (cv_preds, oracle_preds;")
    assert "| 2 | oracle_preds (as submitted) |" in results["markdown"]

    # missing=skip: a file that lacks 3 targets is refused, or scored on the tokens every file has.
    records = json.loads(Path(pool[1]).read_text())
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps(records[3:]))
    short = [f"pool=[{pool[0]},{partial}]", "samplers=[topk,nms_mtr]", "k=[1]", "name=skip"]
    with pytest.raises(PredictionFileError, match=f"3 of the {len(tokens)} val tokens are miss"):
        evaluate.run(selectors_cfg(tmp_path, tiny_world, *short))
    final = evaluate.run(selectors_cfg(tmp_path, tiny_world, *short, "missing=skip"))
    skipped = json.loads((final / "results.json").read_text())
    assert skipped["dropped"] == 3 and skipped["agents"] == len(tokens) - 3
    printed = capsys.readouterr().out
    assert f"note: missing=skip: 3 of the {len(tokens)} val tokens dropped" in printed
    assert "by an earlier run" in printed  # the targets read through the devkit are reused
    assert "3 more dropped: missing from some file" in skipped["markdown"]
    cv = read_prediction_file(pool[0])  # records in the split's order
    per_agent = metrics.min_ade(
        torch.from_numpy(cv.traj), torch.from_numpy(cv.prob), devkit_files.gt, 1
    )
    cv_skipped = next(r for r in skipped["rows"] if r["ensemble"] == "cv_preds")
    assert cv_skipped["minADE"] == pytest.approx(per_agent[3:].mean().item(), abs=1e-6)


def fabricated(root: Path, agents: int = 6):
    targets = fabricate_world(root, agents=agents, families=("pgp",), seeds=2, splits=("val",))
    return targets["val"]


def write_file(path: Path, targets, model: str = "cv", keep=None) -> Path:
    """A prediction file of a fabricated member of family ``model`` (global, 10 modes)."""
    traj, prob = member_proposals(targets, model, seed=0)
    rows = list(range(len(targets.tokens))) if keep is None else keep
    tokens = [targets.tokens[i] for i in rows]
    return write_submission(path, tokens, traj[rows, 0], prob[rows, 0])


def test_mixed_ensemble_pools_trained_members_and_a_file(tmp_path):
    targets = fabricated(tmp_path)
    write_file(tmp_path / "files" / "val" / "cv.json", targets)
    cfg = {
        "name": "mix",
        "members": [
            {"model": "pgp", "seeds": [0, 1]},
            {"submission": "files/{split}/cv.json", "name": "cv_file", "weight": 2.0},
        ],
    }
    specs = resolve_ensemble(cfg, tmp_path)
    assert specs[:2] == [
        MemberSpec("pgp", "deterministic", 0),
        MemberSpec("pgp", "deterministic", 1),
    ]
    assert specs[2].file("val") == tmp_path / "files" / "val" / "cv.json"
    weights = entry_weights(specs)
    np.testing.assert_allclose(weights, [0.25, 0.25, 0.5])
    trained = load_members(tmp_path, specs[:2], "val")
    split = load_targets(tmp_path, "fakehash", "val")
    files = load_submissions(specs[2:], split.tokens, split.pose, "val", data_hash="fakehash")
    pooled = pool([m.proposals for m in [*trained, *files.members]], weights)
    assert pooled.traj.shape == (6, 30, 12, 2)
    file_prob = files.members[0].proposals.prob[:, 0]
    np.testing.assert_allclose(pooled.weight[:, 20:].numpy(), 0.5 * file_prob, rtol=1e-5)
    np.testing.assert_allclose(pooled.weight.sum(-1).numpy(), 1.0, rtol=1e-5)
    assert files.members[0].proposals.meta["data_hash"] == "fakehash"
    # Commands that read trained members only refuse the file, in one line.
    with pytest.raises(EnsembleError, match="pools trained members only"):
        resolve_members(cfg)


def test_the_example_config_resolves_with_the_devkit_file_under_the_root(tmp_path):
    cfg = OmegaConf.to_container(OmegaConf.load(CONFIGS / "4x_mixed_devkit_cv.yaml"))
    specs = resolve_ensemble(cfg, tmp_path)
    assert len(specs) == 13 and cfg["name"] == "4x_mixed_devkit_cv"
    assert specs[-1].name == "devkit_cv"
    assert specs[-1].file("val") == tmp_path / "devkit" / "val" / "cv_preds.json"
    np.testing.assert_allclose(entry_weights(specs), 1 / 13)


@pytest.mark.parametrize(
    ("entry", "phrase"),
    [
        ({"submission": "a.json", "name": "pgp"}, "also a trained family"),
        ({"submission": "a.json", "name": "x", "colour": 1}, "unknown key(s) ['colour']"),
        ({"submission": "a.json", "weight": 0}, "must be > 0"),
        ({"submission": "a.json", "weight": "heavy"}, "weight must be a number"),
        ({"submission": 3}, "submission must be a file path"),
    ],
)
def test_bad_prediction_file_entries(tmp_path, entry, phrase):
    cfg = {"name": "e", "members": [{"model": "pgp", "seeds": [0]}, entry]}
    with pytest.raises(EnsembleError) as error:
        resolve_ensemble(cfg, tmp_path)
    assert phrase in str(error.value)
    twice = {"name": "e", "members": [{"submission": "a.json"}, {"submission": "b/a.json"}]}
    with pytest.raises(EnsembleError, match="names twice"):
        resolve_ensemble(twice, tmp_path)


def test_missing_skip_keeps_the_tokens_every_file_has(tmp_path):
    targets = fabricated(tmp_path)
    full = write_file(tmp_path / "full.json", targets, "cv")
    partial = write_file(tmp_path / "partial.json", targets, "lapred", keep=[0, 2, 3, 5])
    specs = [SubmissionSpec(full, "full"), SubmissionSpec(partial, "partial")]
    with pytest.raises(PredictionFileError, match="2 of the 6 val tokens are missing"):
        load_submissions(specs, targets.tokens, targets.pose, "val")
    loaded = load_submissions(specs, targets.tokens, targets.pose, "val", missing="skip")
    kept = [targets.tokens[i] for i in (0, 2, 3, 5)]
    assert loaded.tokens == kept and loaded.dropped == 2
    assert loaded.index.tolist() == [0, 2, 3, 5]
    assert "on 4 of 6 val tokens; 2 dropped" in loaded.summary()
    assert loaded.pooled().traj.shape == (4, 20, 12, 2)
    files = [read_prediction_file(full), read_prediction_file(partial)]
    assert kept_tokens(files, targets.tokens, "val", "skip") == (kept, 2)
    # A trained member follows the kept tokens too.
    member = load_members(tmp_path, [MemberSpec("pgp", "deterministic", 0)], "val")[0]
    narrowed = restrict(member, kept)
    np.testing.assert_array_equal(narrowed.proposals.traj, member.proposals.traj[[0, 2, 3, 5]])


def test_records_with_fewer_modes_are_padded_at_zero_weight(tmp_path):
    targets = fabricated(tmp_path, agents=2)
    traj, prob = member_proposals(targets, "cv", seed=0, modes=3)
    records = []
    for a, token in enumerate(targets.tokens):
        modes = 3 if a == 0 else 2
        p = prob[a, 0, :modes] / prob[a, 0, :modes].sum()
        instance, sample = token.split("_")
        records.append(
            {
                "instance": instance,
                "sample": sample,
                "prediction": traj[a, 0, :modes].tolist(),
                "probabilities": p.tolist(),
            }
        )
    path = tmp_path / "ragged.json"
    path.write_text(json.dumps(records))
    file = read_prediction_file(path)
    assert file.modes.tolist() == [3, 2] and file.prob[1, 2] == 0
    np.testing.assert_array_equal(file.traj[1, 2], file.traj[1, 0])
    loaded = load_submissions([SubmissionSpec(path, "ragged")], targets.tokens, targets.pose, "val")
    assert loaded.pooled().weight[1, 2].item() == 0  # padding for the samplers
    gt = torch.from_numpy(targets.gt).double()
    two = torch.from_numpy(file.traj[1:, :2])
    torch.testing.assert_close(
        metrics.min_ade(
            torch.from_numpy(file.traj[1:]), torch.from_numpy(file.prob[1:]), gt[1:], 3
        ),
        metrics.min_ade(two, torch.from_numpy(file.prob[1:, :2]), gt[1:], 2),
    )


def test_a_plain_list_of_files_becomes_specs_under_the_root(tmp_path):
    specs = file_specs(["a/preds.json", "b/preds.json", str(tmp_path / "cv.json")], tmp_path)
    assert [s.name for s in specs] == ["a/preds", "b/preds", "cv"]
    assert specs[0].path == tmp_path / "a" / "preds.json" and specs[2].weight == 1.0
    with pytest.raises(EnsembleError, match="twice"):
        file_specs(["x.json", "x.json"], tmp_path)
