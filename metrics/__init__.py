"""Motion-forecasting metrics with the nuScenes prediction devkit's definitions.

Per-agent functions (torch in, torch [A] out, batched, any device):

- ``min_ade(pred, prob, gt, k)``, ``min_fde(pred, prob, gt, k)``,
  ``miss_rate(pred, prob, gt, k, threshold=2.0)``: pred [A, K, T, 2], prob [A, K],
  gt [A, T, 2]; modes ranked by probability as the devkit ranks them, the best of the
  first min(k, K); miss when the max pointwise distance is >= threshold.
- ``offroad_rate(pred_global, map_names, dataroot)``: fraction of each agent's K modes
  that leave the drivable area (the devkit's OffRoadRate), loading only the maps in use.
- ``expected_min_ade(pred, prob, futures, k)``, ``expected_min_fde(...)``: the mean over
  F sampled futures [A, F, T, 2] of minADE_k / minFDE_k.
- ``brier_min_ade(pred, prob, gt, k)``, ``brier_min_fde(...)``: minADE_k / minFDE_k plus
  (1 - p)^2, p the renormalised probability of the best mode (Argoverse's; metrics.brier).

Training-time logging (torchmetrics, ``update(pred, prob, gt)``, ``compute()`` = mean):
``MinADE(k)``, ``MinFDE(k)``, ``MissRate(k, threshold=2.0)``, ``BrierMinADE(k)``,
``BrierMinFDE(k)``.

Submodules: ``metrics.devkit_eval`` (``devkit_metrics``: the devkit's own compute_metrics
on arrays), ``metrics.submission`` (``write_submission``, ``read_submission``: the
leaderboard JSON). Bad input raises ``metrics.MetricsError``.
"""

import importlib

# Imported on first use (PEP 562): the off-road rate loads the devkit's map tools and the
# running metrics torchmetrics, about 2.5 s that scoring a table or a CLI error never needs.
_HOMES = {
    "BrierMinADE": "metrics.running",
    "BrierMinFDE": "metrics.running",
    "MetricsError": "common.errors",
    "MinADE": "metrics.running",
    "MinFDE": "metrics.running",
    "MissRate": "metrics.running",
    "brier_min_ade": "metrics.brier",
    "brier_min_fde": "metrics.brier",
    "expected_min_ade": "metrics.displacement",
    "expected_min_fde": "metrics.displacement",
    "min_ade": "metrics.displacement",
    "min_fde": "metrics.displacement",
    "miss_rate": "metrics.displacement",
    "offroad_rate": "metrics.offroad",
}
__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module 'metrics' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOMES[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_HOMES})
