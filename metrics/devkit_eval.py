"""Run the nuScenes devkit's own ``compute_metrics`` on predictions held as arrays.

This is the reference the project's metrics are tested against, and what a user can run to
get the leaderboard's numbers: predictions become devkit ``Prediction`` objects, the
ground truth comes from the devkit's ``PredictHelper``, and the metrics from a devkit config.

``devkit_metrics`` returns one flat dict, keyed by the devkit's metric names:

    {"MinADEK": {1: float, 5: float, 10: float},
     "MinFDEK": {1: ..., 5: ..., 10: ...},
     "MissRateTopK_2": {1: ..., 5: ..., 10: ...},   # name carries the config's tolerance
     "OffRoadRate": float}

(the RowMean aggregate: the mean over agents). Metrics with ``k_to_report`` map k to the
value; the rest map to a float.
"""

from __future__ import annotations

import os
import weakref
from typing import Any

import numpy as np
from nuscenes.eval.prediction.compute_metrics import compute_metrics
from nuscenes.eval.prediction.config import PredictionConfig, load_prediction_config
from nuscenes.eval.prediction.data_classes import Prediction
from nuscenes.prediction import PredictHelper

from common.errors import MetricsError

# A config's OffRoadRate rasterises all four maps when it is built (seconds, ~3 GB on real
# maps), so one config is kept per helper and config name while the helper lives.
_CONFIGS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def split_token(token: str) -> tuple[str, str]:
    """``"<instance>_<sample>"`` -> (instance, sample)."""
    parts = str(token).split("_")
    if len(parts) != 2 or not all(parts):
        raise MetricsError(f"token {token!r} is not '<instance>_<sample>'; fix the tokens")
    return parts[0], parts[1]


def _to_numpy(array) -> np.ndarray:
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    return np.asarray(array, dtype=np.float64)


def to_predictions(tokens: list[str], pred_global, prob) -> list[Prediction]:
    """Devkit ``Prediction`` objects from tokens [A], pred_global [A, K, T, 2], prob [A, K]."""
    pred = _to_numpy(pred_global)
    prob = _to_numpy(prob)
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise MetricsError(f"pred_global must be [A, K, T, 2]; got shape {pred.shape}")
    if prob.shape != pred.shape[:2]:
        raise MetricsError(f"prob must be [A, K] = {list(pred.shape[:2])}; got {list(prob.shape)}")
    if len(tokens) != pred.shape[0]:
        raise MetricsError(f"{len(tokens)} tokens for {pred.shape[0]} predictions; give one each")
    predictions = []
    for token, traj, p in zip(tokens, pred, prob):
        instance, sample = split_token(token)
        try:
            predictions.append(Prediction(instance, sample, traj, p))
        except ValueError as error:
            raise MetricsError(f"prediction for {token}: {str(error).splitlines()[0]}") from None
    return predictions


def make_helper(dataroot: str | os.PathLike, version: str = "v1.0-trainval") -> PredictHelper:
    """A devkit PredictHelper over ``dataroot`` (pass it back in to avoid reloading tables)."""
    from nuscenes import NuScenes

    if not os.path.isdir(os.path.join(dataroot, version)):
        raise MetricsError(f"{dataroot}: no '{version}' folder; point dataroot at a nuScenes root")
    return PredictHelper(NuScenes(version=version, dataroot=str(dataroot), verbose=False))


def load_config(helper: PredictHelper, config_name: str = "predict_2020_icra") -> PredictionConfig:
    """The devkit's evaluation config ``configs/<config_name>.json``, cached per helper."""
    name = config_name if config_name.endswith(".json") else f"{config_name}.json"
    per_helper = _CONFIGS.setdefault(helper, {})
    if name not in per_helper:
        try:
            per_helper[name] = load_prediction_config(helper, name)
        except AssertionError:
            raise MetricsError(f"devkit has no prediction config {name!r}") from None
    return per_helper[name]


def flatten(aggregations: dict[str, dict[str, list[float]]], config: PredictionConfig) -> dict:
    """compute_metrics' nested result -> the flat dict this module documents (RowMean)."""
    flat: dict[str, Any] = {}
    for metric in config.metrics:
        values = aggregations[metric.name]["RowMean"]
        if hasattr(metric, "k_to_report"):
            flat[metric.name] = {int(k): float(v) for k, v in zip(metric.k_to_report, values)}
        else:
            flat[metric.name] = float(values[0])
    return flat


def devkit_metrics(
    pred_global,
    prob,
    tokens: list[str],
    dataroot: str | os.PathLike,
    version: str = "v1.0-trainval",
    config_name: str = "predict_2020_icra",
    helper: PredictHelper | None = None,
) -> dict:
    """The devkit's ``compute_metrics`` on pred_global [A, K, T, 2] (global), prob [A, K]."""
    helper = helper if helper is not None else make_helper(dataroot, version)
    config = load_config(helper, config_name)
    serialized = [p.serialize() for p in to_predictions(tokens, pred_global, prob)]
    return flatten(compute_metrics(serialized, helper, config), config)


def devkit_per_agent(
    pred_global,
    prob,
    tokens: list[str],
    dataroot: str | os.PathLike,
    version: str = "v1.0-trainval",
    config_name: str = "predict_2020_icra",
    helper: PredictHelper | None = None,
) -> dict[str, np.ndarray]:
    """Per-agent values of each devkit metric, {name: [A, len(k_to_report) or 1]}: the rows
    compute_metrics averages (same ground truth, same metric objects)."""
    helper = helper if helper is not None else make_helper(dataroot, version)
    config = load_config(helper, config_name)
    predictions = to_predictions(tokens, pred_global, prob)
    rows = {m.name: np.zeros((len(predictions), m.shape)) for m in config.metrics}
    for i, prediction in enumerate(predictions):
        gt = helper.get_future_for_agent(
            prediction.instance, prediction.sample, config.seconds, in_agent_frame=False
        )
        for metric in config.metrics:
            rows[metric.name][i] = metric(gt, prediction)
    return rows
