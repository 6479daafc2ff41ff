"""Numba CPU kernel of Algorithm 1's refinement on the ADE risk (sampling/algorithm1.py).

`adam_ade(y, w, start, steps, lr, keep_best, slack)` -> (centres [A,k,T,2], risk [A]):
torch tensors in, torch tensors out, CPU float32 or float64. y [A,S,T,2], w [A,S]
(0 = padding, already scaled by the risk's coefficient), start [A,k,T,2]. `steps` Adam
steps (torch.optim.Adam's update, betas 0.9/0.999, eps 1e-8) on sum_s w_s min_j ADE(y_s,
c_j), the nearest centre kept exact with Hamerly bounds (`slack` metres); returns the best
iterate seen when keep_best, else the last. Equal to the torch path in float64 up to
summation order.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from sampling.numba_compile import FASTMATH
from sampling.numba_threads import run_blocks

BETAS = (0.9, 0.999)
EPS = 1e-8


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _adam_block(first, stop, y, w, start, steps, keep_best, floats, out_c, out_r):
    """Agents [first, stop); floats = (lr, beta1, beta2, eps, slack)."""
    s_count, t = y.shape[1], y.shape[2]
    k = start.shape[1]
    real = y.dtype.type
    zero, inf = real(0), real(np.inf)
    inv_t = real(1.0 / t)
    lr, beta1, beta2 = floats[0], floats[1], floats[2]
    eps, slack = real(floats[3]), real(floats[4])
    floor = real(1e-12)
    ys = np.empty((s_count, 2, t), y.dtype)  # the valid proposals, planar
    ws = np.empty(s_count, y.dtype)
    c = np.empty((k, 2, t), y.dtype)
    state = np.empty((5, k, 2, t), y.dtype)  # best, m, v, gradient, previous
    size = k * 2 * t
    flat = state.reshape((5, size))  # views of the same memory, one row per state
    cf = c.reshape(size)
    delta = np.empty(k, y.dtype)
    bounds = np.empty((2, s_count), y.dtype)  # upper, lower
    assign = np.empty(s_count, np.int64)
    for a in range(first, stop):
        n = 0
        for s in range(s_count):
            if w[a, s] > 0:
                for i in range(t):
                    ys[n, 0, i] = y[a, s, i, 0]
                    ys[n, 1, i] = y[a, s, i, 1]
                ws[n] = w[a, s]
                n += 1
        for j in range(k):
            for i in range(t):
                c[j, 0, i] = start[a, j, i, 0]
                c[j, 1, i] = start[a, j, i, 1]
        for j in range(k):
            for d in range(2):
                for i in range(t):
                    state[0, j, d, i] = c[j, d, i]
                    state[1, j, d, i] = zero
                    state[2, j, d, i] = zero
        for s in range(n):  # every bound stale: the first step finds each nearest centre
            bounds[0, s] = inf
            bounds[1, s] = -inf
        best_r = inf
        for step in range(steps + 1):
            r = zero
            for e in range(size):
                flat[3, e] = zero
            for s in range(n):
                if bounds[0, s] > bounds[1, s] - slack:  # stale: the exact nearest two
                    best = inf
                    second = inf
                    arg = 0
                    for j in range(k):
                        total = zero
                        for i in range(t):
                            dx = c[j, 0, i] - ys[s, 0, i]
                            dy = c[j, 1, i] - ys[s, 1, i]
                            total += np.sqrt(dx * dx + dy * dy)
                        dist = total * inv_t
                        if dist < best:
                            second = best
                            best = dist
                            arg = j
                        elif dist < second:
                            second = dist
                    assign[s] = arg
                    bounds[1, s] = second
                j = assign[s]
                # The loss, and its gradient d ADE / d c_t = (c_t - y_t) / (T ||c_t - y_t||)
                # (0 at a zero distance) into the centre's, in one pass.
                scale = ws[s] * inv_t
                total = zero
                for i in range(t):
                    dx = c[j, 0, i] - ys[s, 0, i]
                    dy = c[j, 1, i] - ys[s, 1, i]
                    dist = np.sqrt(dx * dx + dy * dy)
                    total += dist
                    f = scale / (dist if dist > floor else floor)
                    state[3, j, 0, i] += dx * f
                    state[3, j, 1, i] += dy * f
                loss = total * inv_t
                bounds[0, s] = loss
                r += ws[s] * loss
            if not keep_best or r < best_r:
                best_r = r
                for e in range(size):
                    flat[0, e] = cf[e]
            if step == steps:
                break
            # torch.optim.Adam (no weight decay, no amsgrad), step number step + 1.
            bias1 = 1.0 - beta1 ** (step + 1)
            bias2_sqrt = real(np.sqrt(1.0 - beta2 ** (step + 1)))
            step_size = real(-lr / bias1)
            one_minus_b1, b2, one_minus_b2 = real(1.0 - beta1), real(beta2), real(1.0 - beta2)
            for e in range(size):  # over every (centre, coordinate, step) at once
                g = flat[3, e]
                flat[4, e] = cf[e]
                m = flat[1, e] + one_minus_b1 * (g - flat[1, e])
                v = flat[2, e] * b2 + one_minus_b2 * g * g
                flat[1, e] = m
                flat[2, e] = v
                cf[e] += step_size * (m / (np.sqrt(v) / bias2_sqrt + eps))
            moved_max = zero  # loosen the bounds by how far (ADE) each centre moved
            for j in range(k):
                total = zero
                for i in range(t):
                    dx = c[j, 0, i] - state[4, j, 0, i]
                    dy = c[j, 1, i] - state[4, j, 1, i]
                    total += np.sqrt(dx * dx + dy * dy)
                delta[j] = total * inv_t
                moved_max = max(moved_max, delta[j])
            for s in range(n):
                bounds[0, s] += delta[assign[s]]
                bounds[1, s] -= moved_max
        for j in range(k):
            for i in range(t):
                out_c[a, j, i, 0] = state[0, j, 0, i]
                out_c[a, j, i, 1] = state[0, j, 1, i]
        out_r[a] = best_r


def adam_ade(
    y: torch.Tensor,
    w: torch.Tensor,
    start: torch.Tensor,
    steps: int,
    lr: float,
    keep_best: bool,
    slack: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Algorithm 1's Adam refinement on the ADE risk: (centres [A,k,T,2], risk [A])."""
    y_np = y.detach().contiguous().numpy()
    w_np = w.detach().to(y.dtype).contiguous().numpy()
    start_np = start.detach().to(y.dtype).contiguous().numpy()
    out_c = np.empty_like(start_np)
    out_r = np.empty(y_np.shape[0], y_np.dtype)
    floats = np.array([lr, *BETAS, EPS, slack], np.float64)
    run_blocks(
        _adam_block,
        y_np.shape[0],
        (y_np, w_np, start_np, int(steps), bool(keep_best), floats, out_c, out_r),
    )
    return torch.from_numpy(out_c), torch.from_numpy(out_r)
