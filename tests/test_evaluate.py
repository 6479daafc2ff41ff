"""evaluate.py end to end on fabricated members (no training): tables, schema, safety."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

import evaluate
import experiments
import metrics
from common.errors import (
    DataError,
    EnsembleError,
    ExperimentError,
    MbrmError,
    MissingMemberError,
    ProposalFileError,
    ResultsExistError,
    UsageError,
)
from experiments.results import ROW_KEYS
from metrics.submission import write_submission
from tests.fixtures.ensemble import fabricate_world, member_proposals

REPO = Path(__file__).resolve().parents[1]
# Small but complete: every code path of Table I, a fraction of the sampler cost.
FAST = [
    "offroad=false",
    "samplers=[uniform,topk,kmeans,nms_kmeans,mbrm]",
    "nms_grid=[1.0,3.0]",
    "figure1.count=2",
]
CHEAP = FAST[:1] + [
    "samplers=[topk]",
    "oracle=false",
    "nms_threshold=2.0",
    "member_weights.fit=false",
    "figure1.enabled=false",
]


def make_cfg(root: Path, *overrides: str):
    with initialize_config_dir(str(evaluate.CONFIG_DIR), version_base="1.3"):
        return compose("evaluate", overrides=[f"paths.root={root}", *overrides])


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("eval-root")
    made = fabricate_world(root, agents=12, seeds=4, dropout_passes=3)
    return root, made


def test_table1_writes_the_documented_tables(world):
    root, made = world
    final = evaluate.run(make_cfg(root, *FAST, "k=[1,5]", "tune_max_agents=6"))
    assert final == root / "results" / "table1-4x_mixed"
    assert (final / "figures" / "fig1.png").stat().st_size > 10_000
    results = json.loads((final / "results.json").read_text())
    assert results["name"] == "table1-4x_mixed"
    assert {"name", "config", "members", "rows"} <= set(results)
    assert len(results["members"]) == 12
    assert results["config"]["ensemble"]["name"] == "4x_mixed"
    rows = results["rows"]
    for row in rows:
        assert set(ROW_KEYS) <= set(row)
        assert row["offroad"] is None  # offroad=false
    by = {(r["method"], r["ensemble"], r["k"]): r for r in rows}
    assert {r["k"] for r in rows} == {1, 5}
    for k in (1, 5):
        for method in ("uniform", "topk", "kmeans", "nms_kmeans", "mbrm"):
            row = by[(method, "4x_mixed", k)]
            assert row["minADE"] <= row["minFDE"] + 1e-9
            assert row["true_minADE"] is not None  # the fabricated targets carry oracle futures
        for family in ("lapred", "laformer", "pgp"):
            assert by[("topk", family, k)]["seeds"] == [0, 1, 2, 3]
            assert by[("topk", family, k)]["minADE_std"] >= 0
            best = by[("topk (best seed)", family, k)]
            assert best["seed"] in (0, 1, 2, 3)
            assert best["minADE"] <= by[("topk", family, k)]["minADE"] + 1e-9
        assert by[("oracle", "true distribution", k)]["true_minADE"] is not None
        assert float(results["nms_threshold"][str(k)]) in (1.0, 3.0)
        tried = results["nms_tuning"]["minADE"][f"k={k}"]  # threshold -> train_val minADE_k
        assert results["nms_threshold"][str(k)] == float(min(tried, key=tried.get))
        assert ("mbrm (fitted member weights)", "4x_mixed", k) in by
    assert results["nms_tuning"]["split"] == "train_val"
    assert results["nms_tuning"]["agents"] == 6
    assert abs(sum(results["member_weights"].values()) - 1) < 1e-6
    # The fabricated members over-trust "straight": Top-k collapses, MBRM covers the turns.
    assert by[("mbrm", "4x_mixed", 5)]["minADE"] < by[("topk", "4x_mixed", 5)]["minADE"]
    # The table's Top-5 numbers equal an independent recomputation from the files.
    targets = made["val"]
    trajs, weights = [], []
    for member in results["members"]:
        with np.load(member["path"]) as archive:
            trajs.append(archive["traj"][:, 0])
            weights.append(archive["prob"][:, 0] / 12)
    traj, weight = np.concatenate(trajs, 1), np.concatenate(weights, 1)
    top = np.argsort(-weight, axis=1, kind="stable")[:, :5]
    chosen = np.take_along_axis(traj, top[:, :, None, None], axis=1)
    ade = np.linalg.norm(chosen - targets.gt[:, None], axis=-1).mean(-1).min(1).mean()
    assert by[("topk", "4x_mixed", 5)]["minADE"] == pytest.approx(ade, rel=1e-4)
    # Text tables: one markdown line per (ensemble, method), one CSV line per row.
    table = (final / "table.md").read_text()
    assert "| 4x_mixed | mbrm |" in table and "| pgp | topk |" in table
    assert len((final / "table.csv").read_text().strip().splitlines()) == len(rows) + 1


def devkit_like_files(root: Path, made: dict) -> None:
    """root/devkit/<split>/cv_preds.json for val and train_val: a fabricated "cv" member in
    the challenge format, where configs/ensemble/4x_mixed_devkit_cv.yaml reads it."""
    for split, targets in made.items():
        traj, prob = member_proposals(targets, "cv", seed=0)
        write_submission(
            root / "devkit" / split / "cv_preds.json", targets.tokens, traj[:, 0], prob[:, 0]
        )


def test_table1_pools_trained_members_and_a_prediction_file(world):
    """ensemble=4x_mixed_devkit_cv: 12 trained members and a file, under its name; the new
    selectors and the Brier columns in Table I."""
    root, made = world
    devkit_like_files(root, made)
    extra = ["samplers=[topk,nms_mtr,fusion,mbrm]", "k=[1,5]", "tune_max_agents=6"]
    final = evaluate.run(make_cfg(root, *FAST, *extra, "ensemble=4x_mixed_devkit_cv"))
    results = json.loads((final / "results.json").read_text())
    assert final.name == "table1-4x_mixed_devkit_cv" and len(results["members"]) == 13
    assert results["members"][-1]["name"] == "devkit_cv" and results["dropped"] == 0
    assert [w for w in results["member_weights"] if w.startswith("devkit_cv")]
    by = {(r["method"], r["ensemble"], r["k"]): r for r in results["rows"]}
    for k in (1, 5):
        for method in ("topk", "nms_mtr", "fusion", "mbrm"):
            r = by[(method, "4x_mixed_devkit_cv", k)]
            assert r["brier_minFDE"] >= r["minFDE"] and r["brier_minADE"] >= r["minADE"]
        # The file is a family of its own: its modes in its own probability order.
        own = by[("topk", "devkit_cv", k)]
        traj, prob = member_proposals(made["val"], "cv", seed=0)
        expected = metrics.min_ade(
            torch.from_numpy(traj[:, 0]).double(),
            torch.from_numpy(prob[:, 0]).double(),
            torch.from_numpy(made["val"].gt).double(),
            k,
        )
        assert own["minADE"] == pytest.approx(expected.mean().item(), abs=1e-4)
        assert "seeds" not in own and by[("topk", "pgp", k)]["seeds"] == [0, 1, 2, 3]
    assert "brier_minFDE_5" in results["markdown"] and "| devkit_cv | topk |" in results["markdown"]
    # Tuning reads every member on train_val: a missing file there says why and how to skip it.
    tune_file = root / "devkit" / "train_val" / "cv_preds.json"
    tune_file.rename(tune_file.with_suffix(".away"))
    try:
        with pytest.raises(MissingMemberError, match="tuned on tune_split=train_val.*fit=false"):
            evaluate.run(make_cfg(root, *FAST, "ensemble=4x_mixed_devkit_cv", "name=bad"))
    finally:
        tune_file.with_suffix(".away").rename(tune_file)

    # Table II and the sweep pool the file too, under its name.
    final = evaluate.run(
        make_cfg(
            root,
            *CHEAP,
            "experiment=table2",
            "name=table2-with-a-file",
            "experiment.methods=[mbrm]",
            "experiment.compositions=[1x_mixed,4x_mixed_devkit_cv]",
        )
    )
    table2 = json.loads((final / "results.json").read_text())
    assert {r["ensemble"]: r["proposals"] for r in table2["rows"]} == {
        "1x_mixed": 30,
        "4x_mixed_devkit_cv": 130,
    }
    mixed = table2["compositions"][1]
    assert "devkit_cv" in mixed["families"] and "prediction file" in mixed["variants"]
    file_entry = "{submission: 'devkit/{split}/cv_preds.json', name: devkit_cv}"
    final = evaluate.run(
        make_cfg(
            root,
            *CHEAP,
            "experiment=proposal_sweep",
            "name=sweep-with-a-file",
            "k=[5]",
            "experiment.methods=[mbrm]",
            "experiment.max_members_per_family=2",
            f"experiment.files=[{file_entry}]",
        )
    )
    sweep = [
        r
        for r in json.loads((final / "results.json").read_text())["rows"]
        if "members_per_family" in r
    ]
    assert [(r["ensemble"], r["proposals"]) for r in sweep] == [
        ("1x{lapred, laformer, pgp} + devkit_cv", 40),
        ("2x{lapred, laformer, pgp} + devkit_cv", 70),
    ]


def test_results_are_never_overwritten_without_force(world, tmp_path):
    root, _ = world
    cfg = make_cfg(root, *CHEAP, "name=keep", "k=[1,5]")
    first = evaluate.run(cfg)
    before = (first / "results.json").read_text()
    with pytest.raises(ResultsExistError, match="force=true"):
        evaluate.run(make_cfg(root, *CHEAP, "name=keep", "k=[1]"))
    assert (first / "results.json").read_text() == before
    evaluate.run(make_cfg(root, *CHEAP, "name=keep", "k=[1]", "force=true"))
    replaced = json.loads((first / "results.json").read_text())
    assert {r["k"] for r in replaced["rows"]} == {1}
    leftovers = [p.name for p in (root / "results").iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_table2_compositions(world):
    root, _ = world
    final = evaluate.run(
        make_cfg(
            root,
            *CHEAP,
            "experiment=table2",
            "experiment.methods=[topk,mbrm]",
            "experiment.compositions=[1x_mixed,3x_pgp,dropout_pgp,4x_mixed]",
        )
    )
    rows = json.loads((final / "results.json").read_text())["rows"]
    proposals = {r["ensemble"]: r["proposals"] for r in rows}
    assert proposals == {"1x_mixed": 30, "3x_pgp": 30, "dropout_pgp": 30, "4x_mixed": 120}
    assert len(rows) == 4 * 2 * 3
    assert {r["method"] for r in rows} == {"topk", "mbrm"}


def test_table2_and_sweep_default_to_both_mbrm_solvers():
    """The paper's "ours" is Algorithm 1: Table II and Fig. 2 run it beside our solver."""
    for experiment, key in (("table2", "methods"), ("proposal_sweep", "methods")):
        cfg = make_cfg(Path("unused"), f"experiment={experiment}")
        assert {"mbrm_paper", "mbrm"} <= set(cfg.experiment[key])


def test_paper_sensitivity_grid(world):
    root, _ = world
    final = evaluate.run(
        make_cfg(
            root,
            *CHEAP,
            "ensemble=1x_mixed",
            "experiment=paper_sensitivity",
            "experiment.steps=[4,8]",
            "k=[1,5]",
        )
    )
    rows = json.loads((final / "results.json").read_text())["rows"]
    paper = [r for r in rows if r["method"].startswith("mbrm_paper")]
    assert len(paper) == 2 * 2 * 2 * 2  # steps x lr x init x k
    assert {(r["steps"], r["lr"], r["init"]) for r in paper} == {
        (s, lr, i) for s in (4, 8) for lr in (0.1, 0.5) for i in ("proposals", "gaussian")
    }
    reference = [r for r in rows if r["method"] == "mbrm"]
    assert [r["k"] for r in reference] == [1, 5]
    for r in rows:
        assert r["seconds"] >= 0 and r["q_risk"] > 0 and r["minADE"] > 0 and r["minFDE"] > 0


def test_proposal_sweep_says_when_fewer_seeds_exist(world):
    root, _ = world
    final = evaluate.run(
        make_cfg(
            root, *CHEAP, "experiment=proposal_sweep", "k=[5]", "experiment.methods=[topk,kmeans]"
        )
    )
    results = json.loads((final / "results.json").read_text())
    assert results["members_per_family"] == 4
    assert "only 4 members per family" in results["notes"][0]
    sweep = [r for r in results["rows"] if "members_per_family" in r]
    assert sorted({r["proposals"] for r in sweep}) == [30, 60, 90, 120]
    base = next(r for r in results["rows"] if r["ensemble"].startswith("base"))
    for row in sweep:
        assert row["delta_minADE"] == pytest.approx(row["minADE"] - base["minADE"])
    assert (final / "figures" / "fig2.png").stat().st_size > 5_000


def test_bad_inputs_are_clear_errors(world, tmp_path):
    root, made = world
    with pytest.raises(UsageError, match="unknown sampler 'bogus'.*valid: .*topk"):
        evaluate.run(make_cfg(root, *CHEAP, "name=bad", "samplers=[topk,bogus]"))
    with pytest.raises(
        MissingMemberError, match="python train.py model=lapred variant=dropout seed=7"
    ):
        evaluate.run(
            make_cfg(
                root,
                *CHEAP,
                "name=bad",
                "ensemble.members=[{model: lapred, variant: dropout, seeds: [7]}]",
            )
        )
    with pytest.raises(EnsembleError, match="larger than the 10 pooled"):
        evaluate.run(
            make_cfg(
                root,
                *CHEAP,
                "name=bad",
                "ensemble=1x_mixed",
                "ensemble.members=[{model: pgp, seeds: [0]}]",
                "k=[11]",
            )
        )
    with pytest.raises(EnsembleError, match="is empty"):
        evaluate.run(make_cfg(root, *CHEAP, "name=bad", "ensemble.members=[]"))
    # A results path that cannot be a folder (as root, chmod cannot make one read-only).
    blocked = tmp_path / "blocked"
    blocked.mkdir()
    (blocked / "results").write_text("not a folder")
    with pytest.raises(ExperimentError, match="cannot write results"):
        evaluate.run(make_cfg(blocked, *CHEAP))
    # Settings out of range or of the wrong kind, before any work.
    for override, phrase in [
        ("k=[0,5]", r"k=\[0, 5\]: 0 must be >= 1"),
        ("miss_threshold=0", "miss_threshold=0 must be > 0"),
        ("nms_threshold=-1", "nms_threshold=-1 is not auto or a number > 0"),
        ("tune_max_agents=0", "tune_max_agents=0 must be >= 1"),
        ("experiment.name=nosuch", "'nosuch' is not an experiment .*table1"),
        ("experiment.name=workbench", "module experiments.workbench is not an experiment"),
    ]:
        with pytest.raises(MbrmError, match=phrase):
            evaluate.run(make_cfg(root, *CHEAP, "name=bad", override))
    for overrides, phrase in [
        (["experiment=selectors"], "experiment=selectors needs the files to pool: pool='\\[a"),
        (["experiment=selectors", "pool=a.json"], "pool='a.json' is not a list of files"),
        (["experiment=selectors", "pool=[a.json,'']"], r"pool\[1\]='' is not a file path"),
        (["pool=[a.json]"], "read by experiment=selectors only, not experiment=table1"),
        (["experiment=selectors", "pool=[a.json]", "missing=drop"], "missing='drop'"),
        (["experiment=selectors", "pool=[nosuch.json]"], "prediction file .*nosuch.json is miss"),
    ]:
        with pytest.raises(MbrmError, match=phrase):
            evaluate.run(make_cfg(root, *CHEAP, "name=bad", *overrides))
    with pytest.raises(MbrmError, match="experiment.max_members_per_family=0 must be >= 1"):
        evaluate.run(
            make_cfg(
                root, *CHEAP, "experiment=proposal_sweep", "experiment.max_members_per_family=0"
            )
        )
    assert not (root / "results" / "bad").exists()


def test_nan_member_is_refused_with_member_and_token(tmp_path):
    made = fabricate_world(tmp_path, agents=4, families=("pgp",), seeds=1, splits=("val",))
    path = tmp_path / "members/pgp/deterministic/seed=0/proposals/val.npz"
    with np.load(path) as archive:
        entries = {name: archive[name] for name in archive.files}
    entries["traj"][2, 0, 3, 5, 1] = np.nan
    np.savez(path, **entries)
    only_pgp = "ensemble.members=[{model: pgp, seeds: [0]}]"
    with pytest.raises(ProposalFileError, match="checksum"):  # the checksum sees the edit first
        evaluate.run(make_cfg(tmp_path, *CHEAP, only_pgp))
    import ensemble.proposals as store

    meta = str(entries["meta"])
    entries["checksum"] = np.array(
        store._digest(entries["tokens"], entries["traj"], entries["prob"], meta)
    )
    np.savez(path, **entries)
    with pytest.raises(ProposalFileError, match="NaN") as info:
        evaluate.run(make_cfg(tmp_path, *CHEAP, only_pgp))
    assert "seed=0" in str(info.value) and made["val"].tokens[2] in str(info.value)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions")
def test_read_only_results_folder(world, tmp_path):
    root = tmp_path / "ro"
    (root / "results").mkdir(parents=True)
    os.chmod(root / "results", 0o555)
    try:
        with pytest.raises(ExperimentError, match="cannot write results"):
            evaluate.run(make_cfg(root, *CHEAP))
    finally:
        os.chmod(root / "results", 0o755)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(REPO / "evaluate.py"), *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )


def _one_error_line(done: subprocess.CompletedProcess) -> str:
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith("evaluate.py: error: ")
    return lines[0].removeprefix("evaluate.py: ")


def test_cli_prints_one_line_and_exits_nonzero(tmp_path):
    line = _one_error_line(_cli(f"paths.root={tmp_path}", "ensemble=3x_pgp"))
    assert line.startswith("error: member ")
    assert "python train.py model=pgp variant=deterministic seed=0" in line
    line = _one_error_line(_cli(f"paths.root={tmp_path}", "ensemble=no_such_ensemble"))
    assert "no_such_ensemble" in line and "4x_mixed" in line
    line = _one_error_line(_cli(f"paths.root={tmp_path}", "k=[1,"))
    assert "malformed override" in line


def test_corrupted_targets_file_is_refused(tmp_path):
    fabricate_world(tmp_path, agents=4, families=("pgp",), seeds=1, splits=("val",))
    path = tmp_path / "cache" / "fakehash" / "val" / "targets.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    cfg = make_cfg(tmp_path, *CHEAP, "ensemble.members=[{model: pgp, seeds: [0]}]")
    with pytest.raises(DataError, match="corrupted targets file"):
        evaluate.run(cfg)


TINY_EXPERIMENT = """
from dataclasses import dataclass

from common.markdown import fixed, table
from experiments.config import ExperimentConfig
from experiments.workbench import Outcome, row


@dataclass
class Schema(ExperimentConfig):
    name: str = "tiny"
    method: str = "topk"


def samplers(experiment):
    return [experiment.method]


def run(bench):
    ensemble, method = bench.ensemble(), bench.cfg.experiment.method
    sampler = bench.sampler(method)
    rows = [
        row(method, ensemble.name, k, ensemble.scorer.score(bench.select(sampler, ensemble.pooled, k), k))
        for k in bench.ks
    ]
    return Outcome({"name": None, "experiment": "tiny", "rows": rows})


def findings(results):
    return {"lowest_k": min(results["rows"], key=lambda r: r["minADE"])["k"]}


def markdown(results):
    lines = [[r["k"], fixed(r["minADE"])] for r in results["rows"]]
    return table(["k", "minADE"], lines) + f"\\n\\n- Lowest at k = {results['findings']['lowest_k']}."
"""


def test_a_new_experiment_is_one_module_and_one_yaml(world, tmp_path, monkeypatch):
    """experiments/tiny.py and configs/experiment/tiny.yaml (both temporary) are all it takes:
    the settings check, the run, its findings and markdown in results.json."""
    root, _ = world
    package = tmp_path / "experiments"
    package.mkdir()
    (package / "tiny.py").write_text(TINY_EXPERIMENT)
    monkeypatch.setattr(experiments, "__path__", [*experiments.__path__, str(package)])
    monkeypatch.delitem(sys.modules, "experiments.tiny", raising=False)
    configs = tmp_path / "configs"
    shutil.copytree(evaluate.CONFIG_DIR, configs)
    (configs / "experiment" / "tiny.yaml").write_text("name: tiny\ndefault_name: tiny\n")

    def tiny_cfg(*overrides):
        with initialize_config_dir(str(configs), version_base="1.3"):
            return compose(
                "evaluate", [f"paths.root={root}", *CHEAP, "experiment=tiny", *overrides]
            )

    try:
        final = evaluate.run(tiny_cfg("k=[1,5]"))
        results = json.loads((final / "results.json").read_text())
        assert final.name == "tiny" and [r["k"] for r in results["rows"]] == [1, 5]
        assert results["findings"] == {"lowest_k": 5}  # minADE_5 <= minADE_1 always
        assert results["markdown"].endswith("- Lowest at k = 5.")
        with pytest.raises(MbrmError, match="experiment.methd"):  # its own schema checks it
            evaluate.run(tiny_cfg("+experiment.methd=topk", "name=bad"))
        with pytest.raises(UsageError, match="unknown sampler 'nosuch'"):  # and its samplers
            evaluate.run(tiny_cfg("+experiment.method=nosuch", "name=bad"))
    finally:
        sys.modules.pop("experiments.tiny", None)
