"""The devkit's order of modes: by probability, highest first, ties as the devkit breaks them.

The devkit ranks with ``np.flip(probabilities.argsort(axis=-1), axis=-1)`` on float64
probabilities. ``argsort``'s default kind is not stable: on CPUs with AVX-512 numpy >= 1.25
sorts 64-bit keys with a sorting network, so the order of tied modes depends on the machine.
The only way to equal the devkit on every machine is to run that same numpy call, which is
what this module does (one small host copy of ``prob [A, K]``; the metric itself stays on the
tensor's device).
"""

import numpy as np
import torch


def devkit_mode_order(prob: torch.Tensor) -> torch.Tensor:
    """Indices [A, K] (long, on ``prob``'s device) of the modes, most probable first."""
    # float64 like the devkit (it sees probabilities through JSON): float32 and float64 keys
    # take different sorting networks, so ties would come out in a different order.
    host = prob.detach().to("cpu", torch.float64).numpy()
    order = np.flip(host.argsort(axis=-1), axis=-1).copy()
    return torch.from_numpy(order).to(prob.device)
