"""Samplers: pick k trajectories (and probabilities) from the pooled proposals q(y).

`get_sampler(name, **options)(traj [A,S,T,2], weight [A,S], k)` -> `Selection`;
`expected_risk(selection, traj, weight)` -> E_q[minADE_k] per agent. See README.md.
"""

from sampling.offroad import OffroadField
from sampling.registry import SAMPLERS, Sampler, get_sampler
from sampling.risk import expected_risk
from sampling.types import SamplingError, Selection

__all__ = [
    "SAMPLERS",
    "OffroadField",
    "Sampler",
    "SamplingError",
    "Selection",
    "expected_risk",
    "get_sampler",
]
