"""evaluate.py experiment=map_risk on tiny trained members (a real map, the devkit's
OffRoadRate): rows per lambda and k, lambda = 0 equal to plain MBRM, and the figure."""

import json

import pytest
import torch
from hydra import compose, initialize_config_dir

import evaluate
from tests.helpers import REPO

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ENSEMBLE = [
    "ensemble.name=tiny",
    "ensemble.members=[{model:lapred,seeds:[0]},{model:pgp,seeds:[0]},"
    "{model:lapred,variant:dropout,seeds:[0]}]",
]


def _run(root, *overrides):
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        cfg = compose("evaluate", overrides=[f"paths.root={root}", *ENSEMBLE, *overrides])
    return evaluate.run(cfg)


def test_lambda_sweep_rows_and_figure(trained_root):
    final = _run(trained_root, "experiment=map_risk", "experiment.lambdas=[0,2]", "force=true")
    results = json.loads((final / "results.json").read_text())
    rows = [r for r in results["rows"] if "lambda" in r]
    assert {(r["lambda"], r["k"]) for r in rows} == {(0.0, 5), (0.0, 10), (2.0, 5), (2.0, 10)}
    for r in rows:
        assert 0.0 <= r["offroad"] <= 1.0 and r["minADE"] > 0 and r["MR"] is not None
    pooled = next(r for r in results["rows"] if r["method"].startswith("pooled"))
    assert 0.0 <= pooled["offroad"] <= 1.0
    assert (final / "figures" / "map_risk.png").stat().st_size > 5_000
    # lambda = 0 is plain MBRM: the same numbers as Table I's mbrm row.
    table = _run(
        trained_root,
        "samplers=[mbrm]",
        "k=[5,10]",
        "member_weights.fit=false",
        "oracle=false",
        "figure1.enabled=false",
        "name=tiny-table1",
        "force=true",
    )
    plain = {
        r["k"]: r
        for r in json.loads((table / "results.json").read_text())["rows"]
        if r["method"] == "mbrm"
    }
    for r in rows:
        if r["lambda"] == 0.0:
            assert r["minADE"] == pytest.approx(plain[r["k"]]["minADE"], abs=1e-6)
            assert r["offroad"] == pytest.approx(plain[r["k"]]["offroad"], abs=1e-9)
    assert torch.isfinite(torch.tensor([r["q_risk"] for r in rows])).all()
