"""Displacement metrics, expected risk and torchmetrics classes against the nuScenes devkit.

The devkit's metric classes run here on numpy arrays (no dataset needed); its own
compute_metrics runs with a stand-in helper that hands it the ground truth.
"""

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from nuscenes.eval.prediction.compute_metrics import compute_metrics
from nuscenes.eval.prediction.config import PredictionConfig
from nuscenes.eval.prediction.data_classes import Prediction
from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, MissRateTopK, RowMean
from torchmetrics.utilities.data import dim_zero_sum

import metrics
from common.errors import MetricsError

KS = [1, 2, 3, 5, 10, 25]
T = 12


def devkit_metric_objects(threshold=2.0):
    return {
        "ade": MinADEK(KS, [RowMean()]),
        "fde": MinFDEK(KS, [RowMean()]),
        "miss": MissRateTopK(KS, [RowMean()], tolerance=threshold),
    }


def devkit_per_agent(pred, prob, gt, threshold=2.0):
    """{name: [A, len(KS)]} from the devkit's metric classes, one Prediction per agent."""
    objects = devkit_metric_objects(threshold)
    rows = {name: [] for name in objects}
    for a in range(len(pred)):
        prediction = Prediction(
            "inst", "samp", pred[a].astype(np.float64), prob[a].astype(np.float64)
        )
        for name, metric in objects.items():
            rows[name].append(metric(gt[a].astype(np.float64), prediction)[0])
    return {name: np.array(v) for name, v in rows.items()}


def ours_per_agent(pred, prob, gt, threshold=2.0):
    p, q, g = (torch.from_numpy(x) for x in (pred, prob, gt))
    return {
        "ade": np.stack([metrics.min_ade(p, q, g, k).double().numpy() for k in KS], 1),
        "fde": np.stack([metrics.min_fde(p, q, g, k).double().numpy() for k in KS], 1),
        "miss": np.stack(
            [metrics.miss_rate(p, q, g, k, threshold).double().numpy() for k in KS], 1
        ),
    }


def random_case(rng, a, k, scale=3.0):
    gt = np.cumsum(rng.normal(0, 1, (a, T, 2)) + [0.0, 1.0], axis=1)
    pred = gt[:, None] + rng.normal(0, scale, (a, k, 1, 2)) * np.linspace(0.1, 1, T)[:, None]
    pred = pred + rng.normal(0, scale / 4, (a, k, T, 2))
    prob = rng.dirichlet(np.ones(k), a)
    return pred, prob, gt


def tied_probabilities(rng, a, k):
    """Few distinct values, uniform rows and all-zero rows: the devkit's sort decides ties."""
    prob = rng.choice([0.05, 0.1, 0.2], (a, k))
    prob[: a // 4] = 1.0 / k
    prob[a // 4 : a // 3] = 0.0
    return prob


def at_two_metres(rng, a, k):
    """Modes whose largest error is exactly 2 m, or one float64 step either side of it.

    The ground truth lies on a 0.25 m grid so gt + offset - gt is exact."""
    gt = np.round(rng.normal(0, 20, (a, T, 2)) * 4) / 4
    pred = gt[:, None] + rng.uniform(-0.5, 0.5, (a, k, T, 2)) * 0.5
    edge = rng.choice([2.0, np.nextafter(2.0, 0.0), np.nextafter(2.0, 4.0)], (a, k))
    step = rng.integers(0, T, (a, k))
    axis = rng.integers(0, 2, (a, k))
    for i in range(a):
        for j in range(k):
            offset = np.zeros(2)
            offset[axis[i, j]] = edge[i, j] * rng.choice([-1, 1])
            pred[i, j, step[i, j]] = gt[i, step[i, j]] + offset
    return pred, gt


def assert_equal_to_devkit(pred, prob, gt, threshold=2.0, rtol=1e-9):
    expected = devkit_per_agent(pred, prob, gt, threshold)
    got = ours_per_agent(pred, prob, gt, threshold)
    for name in expected:
        np.testing.assert_allclose(got[name], expected[name], rtol=rtol, atol=1e-5, err_msg=name)
        # miss is a 0/1 decision: it must agree exactly, not approximately.
        if name == "miss":
            np.testing.assert_array_equal(got[name], expected[name])
    return expected


@pytest.mark.parametrize("k_modes", [1, 3, 6, 10, 12, 25])
def test_random_predictions_equal_devkit(k_modes):
    rng = np.random.default_rng(k_modes)
    pred, prob, gt = random_case(rng, 60, k_modes)
    expected = assert_equal_to_devkit(pred, prob, gt)
    assert 0 < expected["miss"][:, 0].mean() <= 1  # misses and hits both occur at k = 1


@pytest.mark.parametrize("k_modes", [2, 5, 10, 25])
def test_tied_probabilities_equal_devkit(k_modes):
    rng = np.random.default_rng(100 + k_modes)
    pred, _, gt = random_case(rng, 300, k_modes)
    prob = tied_probabilities(rng, 300, k_modes)
    assert_equal_to_devkit(pred, prob, gt)


def test_ties_decide_the_value_like_the_devkit():
    """With uniform probabilities the devkit's (unstable) argsort chooses the top-1 mode."""
    rng = np.random.default_rng(7)
    pred, _, gt = random_case(rng, 200, 10)
    prob = np.full((200, 10), 0.1)
    expected = assert_equal_to_devkit(pred, prob, gt)
    # The tie order matters here: a "first index wins" rule would give other values.
    first_mode = np.linalg.norm(pred[:, 0] - gt, axis=-1).mean(-1)
    assert not np.allclose(expected["ade"][:, 0], first_mode)


def test_distances_exactly_at_two_metres_equal_devkit():
    rng = np.random.default_rng(3)
    pred, gt = at_two_metres(rng, 200, 5)
    prob = rng.dirichlet(np.ones(5), 200)
    expected = assert_equal_to_devkit(pred, prob, gt)
    # Exactly 2 m is a miss (>=): a single mode at exactly 2.0 must count.
    single = np.zeros((1, 1, T, 2))
    single[0, 0, 4] = [2.0, 0.0]
    p, g = torch.from_numpy(single), torch.zeros(1, T, 2, dtype=torch.float64)
    assert metrics.miss_rate(p, torch.ones(1, 1), g, 1).item() == 1.0
    assert metrics.miss_rate(p * np.nextafter(1.0, 0.0), torch.ones(1, 1), g, 1).item() == 0.0
    assert 0 < expected["miss"][:, 0].mean() < 1


def test_large_errors_and_other_thresholds_equal_devkit():
    rng = np.random.default_rng(4)
    pred, prob, gt = random_case(rng, 60, 10, scale=5e3)
    assert_equal_to_devkit(pred, prob, gt)
    pred, prob, gt = random_case(rng, 60, 10)
    assert_equal_to_devkit(pred, prob, gt, threshold=4.0)


def test_fewer_modes_than_k_repeat_the_all_modes_value():
    rng = np.random.default_rng(5)
    pred, prob, gt = random_case(rng, 40, 3)
    expected = assert_equal_to_devkit(pred, prob, gt)
    p, q, g = (torch.from_numpy(x) for x in (pred, prob, gt))
    all_modes = np.linalg.norm(pred - gt[:, None], axis=-1).mean(-1).min(-1)
    for k in (3, 5, 10):
        np.testing.assert_allclose(metrics.min_ade(p, q, g, k).numpy(), all_modes, rtol=1e-12)
    np.testing.assert_allclose(expected["ade"][:, KS.index(10)], all_modes, rtol=1e-12)


def test_float32_inputs_equal_devkit():
    rng = np.random.default_rng(6)
    pred, prob, gt = random_case(rng, 80, 10)
    pred, prob, gt = pred.astype(np.float32), prob.astype(np.float32), gt.astype(np.float32)
    prob[:20] = np.float32(0.1)  # ties in float32
    got = ours_per_agent(pred, prob, gt)
    assert (
        metrics.min_ade(*(torch.from_numpy(x) for x in (pred, prob, gt)), 5).dtype == torch.float32
    )
    expected = devkit_per_agent(pred, prob, gt)
    for name in expected:
        np.testing.assert_allclose(got[name], expected[name], rtol=1e-6, atol=1e-5, err_msg=name)


def test_aggregates_equal_devkit_compute_metrics():
    """The devkit's own compute_metrics (JSON round trip, RowMean) on the same predictions."""
    rng = np.random.default_rng(8)
    pred, prob, gt = random_case(rng, 120, 10)
    prob[:40] = tied_probabilities(rng, 40, 10)
    pred[40:60] = (
        at_two_metres(rng, 20, 10)[0] - at_two_metres(rng, 20, 10)[1][:, None] + gt[40:60, None]
    )
    by_sample = {str(a): gt[a] for a in range(len(gt))}
    helper = SimpleNamespace(
        get_future_for_agent=lambda inst, sample, sec, in_agent_frame: by_sample[sample]
    )
    config = PredictionConfig(list(devkit_metric_objects().values()), seconds=6)
    serialized = [Prediction("i", str(a), pred[a], prob[a]).serialize() for a in range(len(pred))]
    devkit = compute_metrics(serialized, helper, config)
    p, q, g = (torch.from_numpy(x) for x in (pred, prob, gt))
    for j, k in enumerate(KS):
        assert metrics.min_ade(p, q, g, k).mean().item() == pytest.approx(
            devkit["MinADEK"]["RowMean"][j], abs=1e-9
        )
        assert metrics.min_fde(p, q, g, k).mean().item() == pytest.approx(
            devkit["MinFDEK"]["RowMean"][j], abs=1e-9
        )
        assert metrics.miss_rate(p, q, g, k).mean().item() == pytest.approx(
            devkit["MissRateTopK_2.0"]["RowMean"][j], abs=1e-12
        )


def test_batched_and_device_agnostic_outputs():
    rng = np.random.default_rng(9)
    pred, prob, gt = (torch.from_numpy(x) for x in random_case(rng, 7, 4))
    for fn in (metrics.min_ade, metrics.min_fde, metrics.miss_rate):
        out = fn(pred, prob, gt, 2)
        assert out.shape == (7,) and out.device == pred.device and out.dtype == pred.dtype
    if torch.cuda.is_available():
        on_gpu = metrics.min_ade(pred.cuda(), prob.cuda(), gt.cuda(), 2)
        assert on_gpu.device.type == "cuda"
        np.testing.assert_allclose(on_gpu.cpu().numpy(), metrics.min_ade(pred, prob, gt, 2).numpy())


def test_bad_inputs_raise_metrics_error():
    pred, prob, gt = torch.zeros(2, 3, T, 2), torch.ones(2, 3), torch.zeros(2, T, 2)
    with pytest.raises(MetricsError, match="pred must be"):
        metrics.min_ade(pred[..., :1], prob, gt, 1)
    with pytest.raises(MetricsError, match="prob must be"):
        metrics.min_fde(pred, prob[:, :2], gt, 1)
    with pytest.raises(MetricsError, match="gt must be"):
        metrics.miss_rate(pred, prob, gt[:, :5], 1)
    with pytest.raises(MetricsError, match="k must be"):
        metrics.min_ade(pred, prob, gt, 0)
    with pytest.raises(MetricsError, match="futures must be"):
        metrics.expected_min_ade(pred, prob, gt, 1)


# -- expected risk under sampled futures ---------------------------------------------------


def test_expected_min_ade_fde_equal_brute_force_over_futures():
    rng = np.random.default_rng(10)
    a, k_modes, f = 12, 6, 9
    pred, prob, _ = random_case(rng, a, k_modes)
    prob[:4] = tied_probabilities(rng, 4, k_modes)
    futures = np.cumsum(rng.normal(0, 1, (a, f, T, 2)) + [0.0, 1.0], axis=2)
    objects = devkit_metric_objects()
    p, q, fut = (torch.from_numpy(x) for x in (pred, prob, futures))
    for k in (1, 3, 10):
        ade = metrics.expected_min_ade(p, q, fut, k).numpy()
        fde = metrics.expected_min_fde(p, q, fut, k).numpy()
        j = KS.index(k)
        for i in range(a):
            prediction = Prediction("i", "s", pred[i], prob[i])
            brute_ade = np.mean([objects["ade"](futures[i, s], prediction)[0, j] for s in range(f)])
            brute_fde = np.mean([objects["fde"](futures[i, s], prediction)[0, j] for s in range(f)])
            assert ade[i] == pytest.approx(brute_ade, abs=1e-9)
            assert fde[i] == pytest.approx(brute_fde, abs=1e-9)


def test_expected_risk_chunks_agree(monkeypatch):
    from metrics import displacement

    rng = np.random.default_rng(11)
    pred, prob, _ = (torch.from_numpy(x) for x in random_case(rng, 10, 5))
    futures = torch.from_numpy(rng.normal(0, 3, (10, 4, T, 2)))
    whole = metrics.expected_min_ade(pred, prob, futures, 2)
    monkeypatch.setattr(displacement, "_EXPECTED_CHUNK_VALUES", 1)  # one agent per chunk
    np.testing.assert_allclose(
        metrics.expected_min_ade(pred, prob, futures, 2).numpy(), whole.numpy()
    )
    # With one future equal to the ground truth it is the ordinary metric.
    gt = futures[:, 0]
    np.testing.assert_allclose(
        metrics.expected_min_fde(pred, prob, gt[:, None], 3).numpy(),
        metrics.min_fde(pred, prob, gt, 3).numpy(),
    )


# -- torchmetrics ---------------------------------------------------------------------------


def test_torchmetrics_classes_equal_mean_of_functional_values():
    rng = np.random.default_rng(12)
    batches = [
        tuple(torch.from_numpy(x).float() for x in random_case(rng, n, 10)) for n in (5, 17, 3)
    ]
    pairs = [
        (metrics.MinADE(5), lambda p, q, g: metrics.min_ade(p, q, g, 5)),
        (metrics.MinFDE(1), lambda p, q, g: metrics.min_fde(p, q, g, 1)),
        (metrics.MissRate(10, threshold=2.0), lambda p, q, g: metrics.miss_rate(p, q, g, 10, 2.0)),
        (metrics.MissRate(5, threshold=4.0), lambda p, q, g: metrics.miss_rate(p, q, g, 5, 4.0)),
    ]
    for metric, fn in pairs:
        for batch in batches:
            metric.update(*batch)
        expected = torch.cat([fn(*batch).double() for batch in batches]).mean()
        assert metric.compute().item() == pytest.approx(expected.item(), abs=1e-7)
        assert metric.count.item() == 25
        assert metric._reductions["sum"] is dim_zero_sum  # summed across processes
        assert metric._reductions["count"] is dim_zero_sum
        metric.reset()
        metric.update(*batches[0])
        assert metric.compute().item() == pytest.approx(
            fn(*batches[0]).double().mean().item(), abs=1e-7
        )
