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

Training-time logging (torchmetrics, ``update(pred, prob, gt)``, ``compute()`` = mean):
``MinADE(k)``, ``MinFDE(k)``, ``MissRate(k, threshold=2.0)``.

Submodules: ``metrics.devkit_eval`` (``devkit_metrics``: the devkit's own compute_metrics
on arrays), ``metrics.submission`` (``write_submission``, ``read_submission``: the
leaderboard JSON). Bad input raises ``metrics.MetricsError``.
"""

from metrics.displacement import expected_min_ade, expected_min_fde, min_ade, min_fde, miss_rate
from metrics.errors import MetricsError
from metrics.offroad import offroad_rate
from metrics.running import MinADE, MinFDE, MissRate

__all__ = [
    "MetricsError",
    "MinADE",
    "MinFDE",
    "MissRate",
    "expected_min_ade",
    "expected_min_fde",
    "min_ade",
    "min_fde",
    "miss_rate",
    "offroad_rate",
]
