"""Samplers: pick k trajectories (and probabilities) from the pooled proposals q(y).

from sampling import get_sampler, expected_risk
sampler = get_sampler("mbrm")                  # or uniform, categorical, topk, kmeans,
sel = sampler(traj, weight, k=10)              #    nms_kmeans, oracle; mode="paper"
risk = expected_risk(sel.traj, traj, weight)   # E_q[minADE_k] per agent
"""

from sampling.registry import SAMPLERS, Sampler, get_sampler
from sampling.risk import expected_risk
from sampling.types import SamplingError, Selection

__all__ = ["SAMPLERS", "Sampler", "SamplingError", "Selection", "expected_risk", "get_sampler"]
