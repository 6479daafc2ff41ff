"""The synthetic world: loaded by nuscenes-devkit like real nuScenes, deterministic,
with oracle futures, sensible traffic, and clear errors on bad input."""

from __future__ import annotations

import filecmp
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from nuscenes import NuScenes
from nuscenes.eval.prediction.splits import get_prediction_challenge_split
from nuscenes.map_expansion import arcline_path_utils
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.prediction import PredictHelper

from data.devkit import TABLES as DEVKIT_TABLES  # noqa: E402
from data.synthetic import PRESETS, WorldError, generate_world
from data.synthetic.presets import CANVAS
from data.synthetic.stats import endpoint_groups, multimodal_share

ROOT = Path(__file__).resolve().parents[1]
TABLES = list(DEVKIT_TABLES)


@pytest.fixture(scope="module")
def helper(tiny_world) -> PredictHelper:
    return PredictHelper(NuScenes("v1.0-trainval", dataroot=str(tiny_world), verbose=False))


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "data.synthetic", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_layout_and_manifest(tiny_world):
    for t in TABLES:
        assert (tiny_world / "v1.0-trainval" / f"{t}.json").is_file(), t
    for name in CANVAS:
        m = json.loads((tiny_world / "maps" / "expansion" / f"{name}.json").read_text())
        assert m["version"] == "1.3" and m["canvas_edge"] == list(CANVAS[name])
    manifest = json.loads((tiny_world / "world.json").read_text())
    assert manifest["preset"] == "tiny" and manifest["seed"] == 0 and manifest["generator_version"]
    assert manifest["targets"]["train"] >= 60 and manifest["targets"]["val"] >= 20


def test_splits_are_official_and_non_empty(tiny_world, helper):
    sizes = {
        s: len(get_prediction_challenge_split(s, str(tiny_world)))
        for s in ("train", "train_val", "val")
    }
    assert sizes["train"] >= 60 and sizes["train_val"] >= 20 and sizes["val"] >= 20, sizes
    assert len(get_prediction_challenge_split("mini_train", str(tiny_world))) == 0
    for split in sizes:
        for token in get_prediction_challenge_split(split, str(tiny_world))[:5]:
            inst, sample = token.split("_")
            assert helper.get_sample_annotation(inst, sample)["category_name"].startswith(
                "vehicle."
            )


def test_predict_helper_past_future_and_speeds(tiny_world, helper):
    tokens = get_prediction_challenge_split("val", str(tiny_world))
    speeds = []
    for token in tokens:
        inst, sample = token.split("_")
        future = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=True)
        past = helper.get_past_for_agent(inst, sample, 2, in_agent_frame=False)
        assert future.shape == (12, 2)
        assert past.shape[0] >= 2 and past.shape[1] == 2
        speeds.append(helper.get_velocity_for_agent(inst, sample))
        # Box centres move at most ~10 m per 0.5 s and the heading points along the motion.
        glob = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=False)
        assert np.linalg.norm(np.diff(glob, axis=0), axis=1).max() < 12.0
    speeds = np.array(speeds)
    assert np.isfinite(speeds).all() and speeds.min() > 0.5 and 4.0 < np.median(speeds) < 16.0


def test_map_queries(tiny_world, helper):
    token = get_prediction_challenge_split("train", str(tiny_world))[0]
    inst, sample = token.split("_")
    ann = helper.get_sample_annotation(inst, sample)
    m = NuScenesMap(str(tiny_world), helper.get_map_name_from_sample_token(sample))
    x, y = ann["translation"][:2]
    lane = m.get_closest_lane(x, y, radius=2.0)
    assert lane
    recs = m.get_records_in_radius(x, y, 60.0, ["lane", "lane_connector"])
    assert recs["lane"] and recs["lane_connector"]
    assert isinstance(m.get_outgoing_lane_ids(lane), list)
    poses = m.discretize_lanes(recs["lane"] + recs["lane_connector"], 0.5)
    assert all(len(p) >= 2 for p in poses.values())
    layers = m.layers_on_point(x, y)
    assert layers["drivable_area"] and (
        layers["lane"] or m.layers_on_point(x, y, ["lane_connector"])["lane_connector"]
    )
    # Every lane's arcline path ends where its outgoing lanes start.
    for tok in recs["lane"][:20]:
        end = arcline_path_utils.discretize_lane(m.get_arcline_path(tok), 0.5)[-1]
        for out in m.get_outgoing_lane_ids(tok):
            start = m.get_arcline_path(out)[0]["start_pose"]
            assert math.dist(end[:2], start[:2]) < 0.05


def test_road_network_content(tiny_world):
    m = json.loads((tiny_world / "maps" / "expansion" / "boston-seaport.json").read_text())
    assert m["lane"] and m["lane_connector"] and m["drivable_area"]
    assert m["stop_line"] and m["ped_crossing"] and m["walkway"] and m["carpark_area"]
    assert any(s["is_intersection"] for s in m["road_segment"])
    conn = m["connectivity"]
    assert set(conn) == {r["token"] for r in m["lane"] + m["lane_connector"]}
    assert set(m["arcline_path_3"]) == set(conn)
    shapes = {p["shape"] for paths in m["arcline_path_3"].values() for p in paths}
    assert {"LSR", "LSL", "RSR"} <= shapes  # straights, left and right arcs
    lanes = {r["token"] for r in m["lane"]}
    # Junctions with a choice (forks in the lane graph) and merges.
    assert any(len(conn[t]["outgoing"]) >= 3 for t in lanes)
    assert any(len(conn[t]["incoming"]) >= 2 for t in lanes)
    xs = np.array([n["x"] for n in m["node"]])
    ys = np.array([n["y"] for n in m["node"]])
    w, h = CANVAS["boston-seaport"]
    assert xs.min() > 0 and ys.min() > 0 and xs.max() < w and ys.max() < h


def test_oracle_files(tiny_world):
    for split in ("train_val", "val"):
        z = np.load(tiny_world / "oracle" / f"{split}.npz")
        tokens, futures = z["tokens"], z["futures"]
        assert tokens.tolist() == get_prediction_challenge_split(split, str(tiny_world))
        assert futures.shape == (len(tokens), PRESETS["tiny"].oracle_futures, 12, 2)
        assert futures.dtype == np.float32 and np.isfinite(futures).all()


def test_ground_truth_is_a_draw_from_the_oracle(tiny_world, helper):
    """The recorded future lies close to one of the oracle futures (annotation noise is cm)."""
    z = np.load(tiny_world / "oracle" / "val.npz")
    errors = []
    for token, fut in zip(z["tokens"], z["futures"]):
        gt = helper.get_future_for_agent(*str(token).split("_"), 6, in_agent_frame=False)
        assert np.linalg.norm(fut[:, 0] - gt[0], axis=-1).min() < 1.0  # same state at t0
        errors.append(np.linalg.norm(fut - gt, axis=-1).mean(-1).min())
    assert np.median(errors) < 0.5


def test_oracle_futures_spread(tiny_world):
    z = np.load(tiny_world / "oracle" / "val.npz")
    spread = np.linalg.norm(
        z["futures"][:, :, -1] - z["futures"][:, :, -1].mean(1, keepdims=True), axis=-1
    )
    assert spread.mean() > 0.5  # futures are not all identical


def test_endpoint_groups():
    a = np.zeros((10, 2))
    b = a + [20.0, 0.0]
    assert endpoint_groups(np.concatenate([a, b])) == 2
    assert endpoint_groups(np.linspace([0, 0], [40, 0], 30)) == 1  # a chain links up
    assert endpoint_groups(np.concatenate([a, b[:1]]), min_size=2) == 1
    assert (
        multimodal_share(
            np.stack([np.concatenate([a, b])[:, None].repeat(12, 1), np.zeros((20, 12, 2))])
        )
        == 0.5
    )


def test_same_seed_same_bytes_other_seed_differs(tmp_path, tiny_world):
    again = generate_world(tmp_path / "again", "tiny", 0)
    cmp = filecmp.dircmp(tiny_world, again)
    files = [p.relative_to(tiny_world) for p in tiny_world.rglob("*") if p.is_file()]
    assert files and not cmp.left_only and not cmp.right_only
    for rel in files:
        assert (tiny_world / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = generate_world(tmp_path / "other", "tiny", 1)
    assert (other / "v1.0-trainval" / "sample_annotation.json").read_bytes() != (
        again / "v1.0-trainval" / "sample_annotation.json"
    ).read_bytes()


def _used_map_offroad(helper: PredictHelper, root: Path, map_name: str):
    """The devkit's OffRoadRate with only the used map's mask rasterised (the official
    constructor rasterises all four canvases, ~3 GB; the slow test runs that path)."""
    from nuscenes.eval.prediction.metrics import OffRoadRate, RowMean

    metric = OffRoadRate.__new__(OffRoadRate)
    metric._aggregators = [RowMean()]
    metric.helper = helper
    metric.pixels_per_meter = 10
    metric.number_of_points = 200
    mask = NuScenesMap(str(root), map_name).get_map_mask(None, 0, ["drivable_area"], None)[0]
    metric.drivable_area_polygons = {map_name: mask}
    return metric


def test_devkit_baselines_and_ground_truth_on_road(tiny_world, helper):
    from nuscenes.eval.prediction.data_classes import Prediction
    from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, RowMean
    from nuscenes.prediction.models.physics import ConstantVelocityHeading, PhysicsOracle

    tokens = get_prediction_challenge_split("val", str(tiny_world))
    offroad = _used_map_offroad(helper, tiny_world, "boston-seaport")
    ade, fde = MinADEK([1], [RowMean()]), MinFDEK([1], [RowMean()])
    results = {}
    for model in (ConstantVelocityHeading(6, helper), PhysicsOracle(6, helper)):
        rows = []
        for t in tokens:
            pred = model(t)
            gt = helper.get_future_for_agent(pred.instance, pred.sample, 6, in_agent_frame=False)
            rows.append([float(np.ravel(m(gt, pred))[0]) for m in (ade, fde, offroad)])
        results[type(model).__name__] = np.mean(rows, axis=0)
    gt_off = []
    for t in tokens:
        inst, sample = t.split("_")
        future = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=False)
        gt_off.append(
            float(np.ravel(offroad(future, Prediction(inst, sample, future[None], np.ones(1))))[0])
        )
    assert np.mean(gt_off) <= 0.02
    cv, phys = results["ConstantVelocityHeading"], results["PhysicsOracle"]
    assert cv[1] > 1.0  # constant velocity is wrong by metres at 6 s, not centimetres
    assert 0.0 < phys[0] < cv[0] * 1.5
    assert np.isfinite(cv).all() and np.isfinite(phys).all()


@pytest.mark.slow
def test_baseline_metrics_official_config(tiny_world):
    from data.synthetic.devkit_baselines import baseline_metrics, main

    res = baseline_metrics(tiny_world, "val")
    cv, phys, gt = res["ConstantVelocityHeading"], res["PhysicsOracle"], res["GroundTruth"]
    assert gt["OffRoadRate"] <= 0.02 and gt["minADE_1"] < 1e-6
    assert cv["minFDE_1"] > 1.0
    for row in (cv, phys):
        assert {"minADE_1", "minADE_5", "minADE_10", "minFDE_1", "MR_1", "OffRoadRate"} <= set(row)
        assert all(np.isfinite(v) for v in row.values())
    assert main(["--dataroot", str(tiny_world / "missing")]) == 2


def test_python_api_errors(tmp_path):
    with pytest.raises(WorldError, match="unknown preset"):
        generate_world(tmp_path / "a", "huge", 0)
    for bad in (-1, 2**40, 1.5, "3", True):
        with pytest.raises(WorldError, match="seed"):
            generate_world(tmp_path / "a", "tiny", bad)
    with pytest.raises(WorldError, match="oracle_futures"):
        generate_world(tmp_path / "a", "tiny", 0, oracle_futures=0)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    with pytest.raises(WorldError, match="--force"):
        generate_world(tmp_path / "full", "tiny", 0)
    assert (tmp_path / "full" / "keep.txt").read_text() == "x"


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--preset", "huge"], "unknown preset"),
        (["--seed", "abc"], "not an integer"),
        (["--seed", "-3"], "bad seed"),
        (["--oracle-futures", "0"], "oracle_futures"),
    ],
)
def test_cli_bad_input(tmp_path, args, needle):
    r = _cli("--out", str(tmp_path / "w"), *args)
    assert r.returncode != 0 and needle in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "w").exists()


def test_cli_existing_folder_and_unwritable(tmp_path):
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "x").write_text("x")
    r = _cli("--out", str(tmp_path / "w"))
    assert r.returncode != 0 and "--force" in r.stderr and "Traceback" not in r.stderr
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = _cli("--out", str(blocker / "world"))
    assert r.returncode != 0 and "cannot write" in r.stderr and "Traceback" not in r.stderr


def test_cli_generates_and_force_replaces(tmp_path, tiny_world):
    out = tmp_path / "w"
    out.mkdir()
    (out / "old.txt").write_text("x")
    r = _cli("--out", str(out), "--preset", "tiny", "--seed", "0", "--force")
    assert r.returncode == 0, r.stderr
    assert "targets: train" in r.stdout and "lanes" in r.stdout
    assert not (out / "old.txt").exists()
    # Another process (other hash seed) writes the very same bytes.
    for rel in (
        "v1.0-trainval/sample_annotation.json",
        "maps/expansion/boston-seaport.json",
        "oracle/val.npz",
    ):
        assert (out / rel).read_bytes() == (tiny_world / rel).read_bytes(), rel


def test_interrupted_run_leaves_no_world(tmp_path, monkeypatch):
    import data.synthetic.world as world

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(world, "build_tables", boom)
    with pytest.raises(KeyboardInterrupt):
        generate_world(tmp_path / "w", "tiny", 0)
    assert os.listdir(tmp_path) == []  # neither the world nor its temp folder


@pytest.mark.slow
def test_demo_multimodality_and_baselines(tmp_path):
    """The demo world: >= 30% of val targets have oracle endpoints in >= 2 groups > 5 m apart."""
    from data.synthetic.devkit_baselines import baseline_metrics

    root = generate_world(tmp_path / "demo", "demo", 0)
    z = np.load(root / "oracle" / "val.npz")
    assert multimodal_share(z["futures"]) >= 0.3
    manifest = json.loads((root / "world.json").read_text())
    assert manifest["targets"]["train"] >= 2500 and manifest["targets"]["val"] >= 700
    res = baseline_metrics(root, "val")
    assert res["GroundTruth"]["OffRoadRate"] <= 0.01
    assert res["ConstantVelocityHeading"]["minFDE_1"] > 3.0


def test_ensure_world_reuses_matching_and_refuses_other(tmp_path, tiny_world):
    from data.synthetic import ensure_world

    assert ensure_world(tiny_world, "tiny", 0) == tiny_world
    with pytest.raises(WorldError, match="different world"):
        ensure_world(tiny_world, "tiny", 5)
    made = ensure_world(tmp_path / "new", "tiny", 3, oracle_futures=4)
    assert json.loads((made / "world.json").read_text())["seed"] == 3
    assert np.load(made / "oracle" / "val.npz")["futures"].shape[1] == 4


def test_vehicles_wander_within_their_lane_with_the_set_std_and_correlation():
    """The lateral offset process: stationary std = the vehicle's std, correlation of
    seconds, smooth (the lag), clipped inside the lane."""
    from data.synthetic.traffic import DT, WANDER_MAX, Vehicles, wander, wander_drive_std

    n = 400
    rng = np.random.default_rng(0)
    std = np.full(n, 0.3)
    tau = np.full(n, 4.0)
    fields = {f: np.zeros(n) for f in Vehicles.__dataclass_fields__}
    veh = Vehicles(**fields)
    veh.lat_std, veh.lat_tau = std, tau
    veh.lat_drive = wander_drive_std(std, tau) * rng.standard_normal(n)
    veh.lat = veh.lat_drive.copy()
    for _ in range(300):  # burn in 30 s
        wander(veh, rng.standard_normal(n))
    track = []
    for _ in range(600):  # 60 s
        wander(veh, rng.standard_normal(n))
        track.append(veh.lat.copy())
    track = np.array(track)  # [steps, n]
    assert abs(track.std() - 0.3) < 0.03
    assert np.abs(track).max() <= WANDER_MAX
    lag = int(round(4.0 / DT))
    x = track - track.mean(0)
    corr = (x[:-lag] * x[lag:]).mean() / x.var()
    assert 0.25 < corr < 0.6  # about exp(-1) after one correlation time
    # Smooth: the lateral speed stays a fraction of a metre per second.
    assert np.abs(np.diff(track, axis=0) / DT).std() < 0.3


def test_ground_truth_wanders_tenths_of_a_metre_from_the_lane_centre(tiny_world):
    from data.synthetic.stats import lateral_offsets, main

    offsets = lateral_offsets(tiny_world, "val")
    assert len(offsets) == 24 * 12
    assert 0.1 <= float(np.median(offsets)) <= 0.5
    with pytest.raises(SystemExit) as exited:  # one line on stderr, exit 2
        main(["--dataroot", str(tiny_world / "missing")])
    assert exited.value.code == 2
