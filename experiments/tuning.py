"""Settings tuned on the held-out split (``tune_split``, train_val): the NMS threshold per k
and the member weights."""

from __future__ import annotations

import numpy as np

from common.progress import progress_bar
from ensemble.members import MemberSpec
from ensemble.weights import fit_member_weights
from experiments.scoring import Scorer
from experiments.workbench import Workbench


def tune_nms_thresholds(
    bench: Workbench, specs: list[MemberSpec]
) -> tuple[dict[int, float], dict | None]:
    """Per k, the NMS threshold (metres ADE) with the best minADE_k on the tuning split,
    plus a record of the search (None when the threshold is fixed by the config)."""
    setting = bench.cfg.nms_threshold
    if setting != "auto":
        return {k: setting for k in bench.ks}, None
    split = bench.cfg.tune_split
    members = bench.members(specs, split)
    scorer = bench.scorer(members, split)
    pooled = bench.pooled(members, scorer)
    limit = bench.cfg.tune_max_agents
    if limit is not None and pooled.traj.shape[0] > limit:
        # An evenly spaced subsample: the grid costs len(grid) x len(k) sampler runs.
        index = np.linspace(0, pooled.traj.shape[0] - 1, limit).round().astype(int)
        pooled = pooled.subset(index)
        scorer = Scorer(scorer.targets.subset(index), bench.device, offroad=False)
    grid = list(bench.cfg.nms_grid)
    key = bench.cfg.nms_threshold_option
    best: dict[int, float] = {}
    trials = [(k, t) for k in bench.ks for t in grid]
    scores: dict[tuple[int, float], float] = {}
    for k, threshold in progress_bar(trials, desc=f"tune nms on {split}", leave=False):
        sampler = bench.sampler("nms_kmeans", **{key: threshold})
        scores[(k, threshold)] = scorer.score(bench.select(sampler, pooled, k), k)["minADE"]
    for k in bench.ks:
        best[k] = min(grid, key=lambda t, k=k: scores[(k, t)])
    record = {
        "split": split,
        "agents": int(pooled.traj.shape[0]),
        "minADE": {f"k={k}": {str(t): scores[(k, t)] for t in grid} for k in bench.ks},
    }
    return best, record


def fitted_member_weights(bench: Workbench, specs: list[MemberSpec]) -> np.ndarray:
    """Member weights fitted on the tuning split (``ensemble.weights``)."""
    split = bench.cfg.tune_split
    members = bench.members(specs, split)
    targets = bench.scorer(members, split).targets
    return fit_member_weights(
        [m.proposals for m in members],
        targets.gt,
        bandwidth=bench.cfg.member_weights.bandwidth,
        prior=bench.cfg.member_weights.prior,
    )
