"""metrics.devkit_eval and metrics.submission on a devkit-loadable dataroot, and every project
metric against the devkit's own compute_metrics on the same predictions.

The dataroot is a minimal one written here (one scene on singapore-onenorth, a few agents
driving in a drivable box); the synthetic world generator's ``tiny_world`` is used too when
it is available.
"""

import json

import numpy as np
import pytest
import torch
from nuscenes.eval.prediction import metrics as devkit_metrics_module
from nuscenes.eval.prediction.compute_metrics import compute_metrics
from nuscenes.map_expansion.map_api import NuScenesMap

import metrics
from common.errors import MetricsError
from metrics import devkit_eval, offroad
from metrics.submission import read_submission, write_submission
from tests.test_metrics_offroad import write_map

MAP = "singapore-onenorth"  # its drivable area (tests/test_metrics_offroad.py): a 200 m box
SAMPLES, AGENTS = 20, 6


from data.devkit import TABLES  # noqa: E402


def write_tables(root, version="v1.0-trainval"):
    """The 13 tables of a one-scene world; returns the prediction tokens written."""
    tables = {name: [] for name in TABLES}
    tables["category"].append({"token": "cat0", "name": "vehicle.car", "description": ""})
    tables["visibility"].append({"token": "4", "level": "v80-100", "description": ""})
    tables["sensor"].append({"token": "sen0", "channel": "LIDAR_TOP", "modality": "lidar"})
    tables["calibrated_sensor"].append(
        {
            "token": "cal0",
            "sensor_token": "sen0",
            "translation": [0, 0, 0],
            "rotation": [1, 0, 0, 0],
            "camera_intrinsic": [],
        }
    )
    tables["log"].append(
        {
            "token": "log0",
            "logfile": "",
            "vehicle": "",
            "date_captured": "",
            "location": MAP,
        }
    )
    tables["map"].append(
        {
            "token": "map0",
            "log_tokens": ["log0"],
            "category": "semantic_prior",
            "filename": f"maps/expansion/{MAP}.json",
        }
    )
    samples = [f"s{i:03d}" for i in range(SAMPLES)]
    tables["scene"].append(
        {
            "token": "scn0",
            "name": "scene-0103",
            "description": "",
            "log_token": "log0",
            "nbr_samples": SAMPLES,
            "first_sample_token": samples[0],
            "last_sample_token": samples[-1],
        }
    )
    for i, tok in enumerate(samples):
        ts = 1_000_000 + 500_000 * i
        tables["sample"].append(
            {
                "token": tok,
                "timestamp": ts,
                "scene_token": "scn0",
                "prev": samples[i - 1] if i else "",
                "next": samples[i + 1] if i + 1 < SAMPLES else "",
            }
        )
        tables["ego_pose"].append(
            {
                "token": f"ego{i}",
                "timestamp": ts,
                "translation": [0, 0, 0],
                "rotation": [1, 0, 0, 0],
            }
        )
        tables["sample_data"].append(
            {
                "token": f"sd{i}",
                "sample_token": tok,
                "ego_pose_token": f"ego{i}",
                "calibrated_sensor_token": "cal0",
                "timestamp": ts,
                "fileformat": "pcd",
                "is_key_frame": True,
                "height": 0,
                "width": 0,
                "filename": f"samples/{i}.pcd",
                "prev": f"sd{i - 1}" if i else "",
                "next": f"sd{i + 1}" if i + 1 < SAMPLES else "",
            }
        )
    rng = np.random.default_rng(0)
    for a in range(AGENTS):
        start = rng.uniform(120, 160, 2)
        yaw = rng.uniform(0, 2 * np.pi)
        speed = rng.uniform(2, 8)
        anns = [f"a{a}n{i:03d}" for i in range(SAMPLES)]
        for i, tok in enumerate(anns):
            xy = start + speed * 0.5 * i * np.array([np.cos(yaw), np.sin(yaw)])
            tables["sample_annotation"].append(
                {
                    "token": tok,
                    "sample_token": samples[i],
                    "instance_token": f"inst{a}",
                    "visibility_token": "4",
                    "attribute_tokens": [],
                    "translation": [float(xy[0]), float(xy[1]), 0.0],
                    "size": [2.0, 4.5, 1.6],
                    "rotation": [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))],
                    "prev": anns[i - 1] if i else "",
                    "next": anns[i + 1] if i + 1 < SAMPLES else "",
                    "num_lidar_pts": 10,
                    "num_radar_pts": 0,
                }
            )
        tables["instance"].append(
            {
                "token": f"inst{a}",
                "category_token": "cat0",
                "nbr_annotations": SAMPLES,
                "first_annotation_token": anns[0],
                "last_annotation_token": anns[-1],
            }
        )
    (root / version).mkdir(parents=True)
    for name, records in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(records))
    return [f"inst{a}_{samples[i]}" for i in (4, 6) for a in range(AGENTS)]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("metrics_world")
    write_map(root, MAP)
    tokens = write_tables(root)
    helper = devkit_eval.make_helper(root)
    yield root, tokens, helper
    offroad.clear_mask_cache()


@pytest.fixture
def only_maps_in_use(monkeypatch):
    """The devkit's OffRoadRate rasterises all four official canvases (~3 GB); here it loads
    only the map the world uses, nothing else about it changes."""
    monkeypatch.setattr(
        devkit_metrics_module,
        "load_all_maps",
        lambda helper: {MAP: NuScenesMap(helper.data.dataroot, MAP)},
    )


def predictions_around_truth(helper, tokens, k_modes=10, seed=0):
    """Global predictions [A, K, T, 2] scattered around each target's true future, with some
    tied probabilities; plus that future [A, T, 2]."""
    rng = np.random.default_rng(seed)
    gt = np.stack(
        [helper.get_future_for_agent(*t.split("_"), 6, in_agent_frame=False) for t in tokens]
    )
    spread = rng.choice([0.5, 3.0, 60.0], (len(tokens), k_modes, 1, 1))
    pred = gt[:, None] + rng.normal(0, 1, (len(tokens), k_modes, 12, 2)) * spread
    prob = rng.dirichlet(np.ones(k_modes), len(tokens))
    prob[::3] = 1.0 / k_modes
    return pred, prob, gt


def ours(pred, prob, gt, map_names, root):
    p, q, g = (torch.from_numpy(x) for x in (pred, prob, gt))
    return {
        "MinADEK": {k: metrics.min_ade(p, q, g, k).mean().item() for k in (1, 5, 10)},
        "MinFDEK": {k: metrics.min_fde(p, q, g, k).mean().item() for k in (1, 5, 10)},
        "MissRateTopK_2": {k: metrics.miss_rate(p, q, g, k).mean().item() for k in (1, 5, 10)},
        "OffRoadRate": metrics.offroad_rate(p, map_names, root).mean().item(),
    }


def assert_results_equal(got, expected, tol=1e-5):
    assert set(got) == set(expected)
    for name, value in expected.items():
        if isinstance(value, dict):
            assert set(got[name]) == set(value)
            for k in value:
                assert got[name][k] == pytest.approx(value[k], abs=tol), (name, k)
        else:
            assert got[name] == pytest.approx(value, abs=tol), name


def test_every_metric_equals_devkit_compute_metrics(world, only_maps_in_use):
    root, tokens, helper = world
    pred, prob, gt = predictions_around_truth(helper, tokens)
    result = devkit_eval.devkit_metrics(pred, prob, tokens, root, helper=helper)
    assert_results_equal(ours(pred, prob, gt, [MAP] * len(tokens), root), result)
    assert 0 < result["OffRoadRate"] < 1 and 0 < result["MissRateTopK_2"][1] < 1

    # Per agent, through the same devkit metric objects and ground truth.
    rows = devkit_eval.devkit_per_agent(pred, prob, tokens, root, helper=helper)
    p, q, g = (torch.from_numpy(x) for x in (pred, prob, gt))
    for j, k in enumerate((1, 5, 10)):
        np.testing.assert_allclose(
            metrics.min_ade(p, q, g, k).numpy(), rows["MinADEK"][:, j], atol=1e-9
        )
        np.testing.assert_allclose(
            metrics.min_fde(p, q, g, k).numpy(), rows["MinFDEK"][:, j], atol=1e-9
        )
        np.testing.assert_array_equal(
            metrics.miss_rate(p, q, g, k).numpy(), rows["MissRateTopK_2"][:, j]
        )
    np.testing.assert_array_equal(
        metrics.offroad_rate(p, [MAP] * len(tokens), root).numpy(), rows["OffRoadRate"][:, 0]
    )


def test_fewer_modes_than_k_through_compute_metrics(world, only_maps_in_use):
    root, tokens, helper = world
    pred, prob, gt = predictions_around_truth(helper, tokens, k_modes=3, seed=1)
    result = devkit_eval.devkit_metrics(
        torch.from_numpy(pred).float(), torch.from_numpy(prob), tokens, root, helper=helper
    )
    got = ours(pred.astype(np.float32).astype(np.float64), prob, gt, [MAP] * len(tokens), root)
    assert_results_equal(got, result)
    assert result["MinADEK"][5] == result["MinADEK"][10]


def test_submission_round_trip_and_devkit_reads_it(world, only_maps_in_use, tmp_path):
    root, tokens, helper = world
    pred, prob, _ = predictions_around_truth(helper, tokens, seed=2)
    path = write_submission(
        tmp_path / "out" / "submission.json", tokens, torch.from_numpy(pred), prob
    )
    assert [p.name for p in path.parent.iterdir()] == ["submission.json"]  # no temp left
    back = read_submission(path)
    assert back.tokens == tokens
    np.testing.assert_array_equal(back.traj, pred)
    np.testing.assert_array_equal(back.prob, prob)
    # The file is what the leaderboard's evaluation reads.
    entries = json.loads(path.read_text())
    assert set(entries[0]) == {"instance", "sample", "prediction", "probabilities"}
    config = devkit_eval.load_config(helper)
    direct = devkit_eval.flatten(compute_metrics(entries, helper, config), config)
    assert_results_equal(
        direct, devkit_eval.devkit_metrics(pred, prob, tokens, root, helper=helper), tol=0
    )


def test_submission_and_devkit_eval_bad_input(tmp_path):
    pred, prob = np.zeros((2, 26, 12, 2)), np.full((2, 26), 1 / 26)
    with pytest.raises(MetricsError, match="at most 25"):
        write_submission(tmp_path / "s.json", ["a_b", "c_d"], pred, prob)
    with pytest.raises(MetricsError, match="<instance>_<sample>"):
        write_submission(tmp_path / "s.json", ["ab", "c_d"], pred[:, :5], prob[:, :5])
    with pytest.raises(MetricsError, match="2 tokens for 1"):
        write_submission(tmp_path / "s.json", ["a_b", "c_d"], pred[:1, :5], prob[:1, :5])
    assert not list(tmp_path.iterdir())
    (tmp_path / "bad.json").write_text("[{")
    with pytest.raises(MetricsError, match="not valid JSON"):
        read_submission(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text(json.dumps([{"instance": "a", "sample": "b"}]))
    with pytest.raises(MetricsError, match="entry 0"):
        read_submission(tmp_path / "bad.json")
    with pytest.raises(MetricsError, match="no such submission"):
        read_submission(tmp_path / "missing.json")
    with pytest.raises(MetricsError, match="v1.0-trainval"):
        devkit_eval.make_helper(tmp_path)


@pytest.mark.slow
def test_devkit_metrics_unpatched_loads_all_four_maps(world):
    """The devkit exactly as shipped (OffRoadRate rasterises all four canvases, ~3 GB)."""
    root, tokens, _ = world
    from nuscenes.map_expansion.map_api import locations

    for name in locations:
        if name != MAP:
            write_map_placeholder(root, name)
    helper = devkit_eval.make_helper(root)
    pred, prob, gt = predictions_around_truth(helper, tokens, seed=3)
    result = devkit_eval.devkit_metrics(pred, prob, tokens, root, helper=helper)
    assert_results_equal(ours(pred, prob, gt, [MAP] * len(tokens), root), result)


def write_map_placeholder(root, map_name):
    from tests.test_metrics_offroad import CANVAS, LIST_LAYERS

    canvas = CANVAS.get(
        map_name,
        {
            "singapore-hollandvillage": [2808.3, 2922.9],
            "singapore-queenstown": [3228.6, 3687.1],
        }.get(map_name),
    )
    content = {
        "version": "1.3",
        "canvas_edge": canvas,
        **{n: [] for n in LIST_LAYERS},
        "arcline_path_3": {},
        "connectivity": {},
    }
    (root / "maps" / "expansion" / f"{map_name}.json").write_text(json.dumps(content))


# -- the synthetic world generator's tiny world ----------------------------------------------


@pytest.fixture(scope="module")
def tiny(request):
    import data.synthetic

    if not hasattr(data.synthetic, "generate_world"):
        pytest.skip("data.synthetic.generate_world is not built yet")
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    root = request.getfixturevalue("tiny_world")
    helper = devkit_eval.make_helper(root)
    tokens = get_prediction_challenge_split("val", dataroot=str(root))
    map_names = [helper.get_map_name_from_sample_token(t.split("_")[1]) for t in tokens]
    return root, tokens, helper, map_names


def test_tiny_world_metrics_equal_devkit(tiny, monkeypatch):
    root, tokens, helper, map_names = tiny
    used = sorted(set(map_names))
    monkeypatch.setattr(
        devkit_metrics_module,
        "load_all_maps",
        lambda helper: {m: NuScenesMap(helper.data.dataroot, m) for m in used},
    )
    pred, prob, gt = predictions_around_truth(helper, tokens, seed=4)
    # The true futures themselves are predictions too: a sanity check of the map frame.
    pred[:, 0] = gt
    result = devkit_eval.devkit_metrics(pred, prob, tokens, root, helper=helper)
    assert_results_equal(ours(pred, prob, gt, map_names, root), result)
    rows = devkit_eval.devkit_per_agent(pred, prob, tokens, root, helper=helper)
    got = metrics.offroad_rate(torch.from_numpy(pred), map_names, root).numpy()
    np.testing.assert_array_equal(got, rows["OffRoadRate"][:, 0])
    on_truth = metrics.offroad_rate(torch.from_numpy(gt[:, None]), map_names, root)
    assert on_truth.mean().item() < 0.2  # vehicles in the synthetic world drive on roads
