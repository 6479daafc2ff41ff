"""metrics.offroad_rate against the devkit's own OffRoadRate, on real (devkit-loaded) maps.

The maps here are minimal map-expansion files written into a tmp dir: drivable polygons
(one with a hole) on the official canvases, nothing else. The devkit's OffRoadRate is run
unchanged except that its map loader is pointed at the maps in use (it would otherwise
rasterise all four official canvases, ~3 GB).
"""

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from nuscenes.eval.prediction import metrics as devkit_metrics_module
from nuscenes.eval.prediction.data_classes import Prediction
from nuscenes.eval.prediction.metrics import OffRoadRate, RowMean
from nuscenes.map_expansion.map_api import NuScenesMap

import metrics
from common.errors import MetricsError
from data.synthetic.map_writer import LIST_LAYERS  # the layers every expansion map has
from metrics import offroad

CANVAS = {"singapore-onenorth": [1585.6, 2025.0], "boston-seaport": [2979.5, 2118.1]}

# Drivable areas (x0, y0, x1, y1) per map, and holes cut out of the first one.
AREAS = {
    "singapore-onenorth": [(100.0, 100.0, 300.0, 300.0), (0.0, 0.0, 60.0, 40.0)],
    "boston-seaport": [(500.0, 500.0, 700.0, 560.0)],
}
HOLES = {"singapore-onenorth": [(180.0, 180.0, 220.0, 220.0)], "boston-seaport": []}


def write_map(dataroot, map_name):
    """A devkit-loadable map-expansion file whose only content is drivable area."""
    layers = {name: [] for name in LIST_LAYERS}
    nodes, polygons = layers["node"], layers["polygon"]

    def ring(box, tag):
        x0, y0, x1, y1 = box
        tokens = []
        for j, (x, y) in enumerate([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]):
            nodes.append({"token": f"n{tag}{j}", "x": x, "y": y})
            tokens.append(f"n{tag}{j}")
        return tokens

    for i, box in enumerate(AREAS[map_name]):
        holes = HOLES[map_name] if i == 0 else []
        polygons.append(
            {
                "token": f"p{i}",
                "exterior_node_tokens": ring(box, f"e{i}"),
                "holes": [{"node_tokens": ring(h, f"h{i}{j}")} for j, h in enumerate(holes)],
            }
        )
        layers["drivable_area"].append({"token": f"d{i}", "polygon_tokens": [f"p{i}"]})
    content = {
        "version": "1.3",
        "canvas_edge": CANVAS[map_name],
        **layers,
        "arcline_path_3": {},
        "connectivity": {},
    }
    path = dataroot / "maps" / "expansion" / f"{map_name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content))


@pytest.fixture(scope="module")
def map_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("offroad_maps")
    for name in CANVAS:
        write_map(root, name)
    yield root
    offroad.clear_mask_cache()


def adversarial_modes(rng, n, map_name):
    """Trajectories [n, 12, 2] across area edges, holes, the canvas edge and the origin,
    including ones with 1-3 distinct points (the devkit skips the spline for those)."""
    boxes = AREAS[map_name] + HOLES[map_name]
    out = np.empty((n, 12, 2))
    for i in range(n):
        x0, y0, x1, y1 = boxes[rng.integers(len(boxes))]
        corner = np.array([x0, y0]) if rng.random() < 0.5 else np.array([x1, y1])
        start = corner + rng.normal(0, 3, 2)
        heading = rng.uniform(0, 2 * np.pi)
        speed = rng.choice([0.0, 0.5, 3.0, 8.0])
        steps = np.arange(1, 13)[:, None] * speed * np.array([np.cos(heading), np.sin(heading)])
        traj = start + steps + rng.normal(0, 0.3, (12, 2)) * (speed > 0)
        kind = rng.integers(6)
        if kind == 0:  # stationary: one distinct point
            traj[:] = start
        elif kind == 1:  # 2 or 3 distinct points, repeated
            picks = traj[rng.integers(0, 12, rng.integers(2, 4))]
            traj = picks[rng.integers(0, len(picks), 12)]
        elif kind == 2:  # a repeat of an earlier point in the middle
            traj[6] = traj[2]
        out[i] = traj
    return out


@pytest.fixture(scope="module")
def devkit_offroad(map_root):
    """The devkit's OffRoadRate per agent, built once, its map loader pointed at the maps in
    use: ``devkit_offroad(pred [A, K, T, 2], map_names [A]) -> [A]``."""
    names_of_agents: list[str] = []
    helper = SimpleNamespace(
        data=SimpleNamespace(dataroot=str(map_root)),
        get_map_name_from_sample_token=lambda sample: names_of_agents[int(sample)],
    )
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(
            devkit_metrics_module,
            "load_all_maps",
            lambda helper: {m: NuScenesMap(helper.data.dataroot, m) for m in CANVAS},
        )
        metric = OffRoadRate(helper, [RowMean()])

    def run(pred, map_names):
        names_of_agents[:] = map_names
        ones = np.ones(pred.shape[1])
        return np.array(
            [metric(None, Prediction("i", str(a), pred[a], ones))[0] for a in range(len(pred))]
        )

    return run


def test_offroad_rate_equals_devkit_on_two_maps(map_root, devkit_offroad):
    rng = np.random.default_rng(0)
    a, k = 240, 6
    map_names = ["singapore-onenorth" if i % 3 else "boston-seaport" for i in range(a)]
    pred = np.stack([adversarial_modes(rng, k, m) for m in map_names])
    # The devkit's truncating index: x in (-0.1, 0) still lands on column 0 (on-road here).
    # (agents 1, 2 and 4 are on singapore-onenorth)
    pred[1, 0] = np.array([-0.05, 10.0]) + np.linspace(0, 1, 12)[:, None] * [0.0, 5.0]
    pred[2, 0] = np.array([-0.15, 10.0]) + np.linspace(0, 1, 12)[:, None] * [0.0, 5.0]
    pred[4, 0] = np.array([1585.0, 10.0]) + np.linspace(0, 1, 12)[:, None] * [2.0, 0.0]  # canvas

    expected = devkit_offroad(pred, map_names)
    got = metrics.offroad_rate(torch.from_numpy(pred), map_names, map_root)

    assert got.shape == (a,) and got.dtype == torch.float64
    np.testing.assert_array_equal(got.numpy(), expected)
    # The cases are adversarial, not trivial: both outcomes occur, and the quirks bite.
    assert 0.05 < expected.mean() < 0.95
    per_mode_first = [
        metrics.offroad_rate(pred[i : i + 1, :1], map_names[i : i + 1], map_root) for i in (1, 2, 4)
    ]
    assert [float(v) for v in per_mode_first] == [0.0, 1.0, 1.0]
    # Verdicts are memoised per mode: reordered modes and a fresh cache agree with the first run.
    np.testing.assert_array_equal(metrics.offroad_rate(pred[:, ::-1], map_names, map_root), got)
    offroad.clear_mask_cache()
    np.testing.assert_array_equal(
        metrics.offroad_rate(pred[:40], map_names[:40], map_root), got[:40]
    )


def test_offroad_rate_float32_and_numpy_input(map_root, devkit_offroad):
    rng = np.random.default_rng(1)
    pred32 = np.stack([adversarial_modes(rng, 4, "singapore-onenorth") for _ in range(50)]).astype(
        np.float32
    )
    names = ["singapore-onenorth"] * 50
    expected = devkit_offroad(pred32.astype(np.float64), names)
    from_torch = metrics.offroad_rate(torch.from_numpy(pred32), names, map_root)
    from_numpy = metrics.offroad_rate(pred32, names, map_root)
    assert from_torch.dtype == torch.float32 and from_numpy.dtype == torch.float64
    np.testing.assert_array_equal(from_torch.double().numpy(), expected)
    np.testing.assert_array_equal(from_numpy.numpy(), expected)


def test_masks_are_cached_per_map_and_only_maps_in_use_load(tmp_path, monkeypatch):
    write_map(tmp_path, "singapore-onenorth")  # the only map file under this dataroot
    built = []
    real = offroad._rasterise
    monkeypatch.setattr(
        offroad, "_rasterise", lambda root, name: built.append(name) or real(root, name)
    )
    pred = np.full((3, 2, 12, 2), 20.0)
    names = ["singapore-onenorth"] * 3
    first = metrics.offroad_rate(pred, names, tmp_path)
    start = time.perf_counter()
    again = metrics.offroad_rate(pred, names, tmp_path)
    assert time.perf_counter() - start < 0.5
    assert built == ["singapore-onenorth"]
    np.testing.assert_array_equal(first.numpy(), [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(again.numpy(), first.numpy())
    # A rewritten map file is a new cache key: the mask is rebuilt, not served stale.
    path = tmp_path / "maps" / "expansion" / "singapore-onenorth.json"
    content = json.loads(path.read_text())
    content["drivable_area"] = []
    path.write_text(json.dumps(content))
    np.testing.assert_array_equal(metrics.offroad_rate(pred, names, tmp_path).numpy(), [1.0] * 3)
    assert built == ["singapore-onenorth"] * 2
    offroad.clear_mask_cache()


def test_offroad_rate_bad_input(map_root, tmp_path):
    pred = np.zeros((2, 1, 12, 2))
    with pytest.raises(MetricsError, match="map_names"):
        metrics.offroad_rate(pred, ["singapore-onenorth"], map_root)
    with pytest.raises(MetricsError, match="not a nuScenes map"):
        metrics.offroad_rate(pred, ["atlantis"] * 2, map_root)
    with pytest.raises(MetricsError, match="map expansion file missing"):
        metrics.offroad_rate(pred, ["singapore-queenstown"] * 2, map_root)
    with pytest.raises(MetricsError, match="non-finite"):
        metrics.offroad_rate(np.full((2, 1, 12, 2), np.nan), ["singapore-onenorth"] * 2, map_root)
    with pytest.raises(MetricsError, match=r"\[A, K>=1, T>=1, 2\]"):
        metrics.offroad_rate(np.zeros((2, 12, 2)), ["singapore-onenorth"] * 2, map_root)
