"""evaluate.py experiment=pgp_aggregator on tiny trained members: the PGP member re-predicts
val with k-means (exactly its proposal file) and with MBRM, alone and pooled."""

import json

import pytest
from hydra import compose, initialize_config_dir

import evaluate
from tests.helpers import REPO

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ENSEMBLE = [
    "ensemble.name=tiny",
    "ensemble.members=[{model:lapred,seeds:[0]},{model:pgp,seeds:[0]}]",
]


def test_both_aggregators_alone_and_pooled(trained_root):
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        cfg = compose(
            "evaluate",
            overrides=[f"paths.root={trained_root}", *ENSEMBLE, "experiment=pgp_aggregator"],
        )
    final = evaluate.run(cfg)
    results = json.loads((final / "results.json").read_text())
    rows = results["rows"]
    assert {r["aggregator"] for r in rows} == {"kmeans", "mbrm"}
    single = [r for r in rows if "seed" in r]
    assert {(r["aggregator"], r["k"]) for r in single} == {
        (a, k) for a in ("kmeans", "mbrm") for k in (5, 10)
    }
    assert all(r["ms_per_batch"] > 0 and r["minADE"] > 0 for r in single)
    pooled = [r for r in rows if r["ensemble"] == "tiny"]
    assert len(pooled) == 4 and all(r["method"].startswith("mbrm [pgp") for r in pooled)
    # the k-means run is the member's own proposal file, re-predicted exactly
    assert any("max |diff| 0.00e+00 m" in note for note in results["notes"]), results["notes"]
    by = {(r["aggregator"], r["k"]): r for r in single}
    assert by[("kmeans", 5)]["minADE"] != by[("mbrm", 5)]["minADE"]
