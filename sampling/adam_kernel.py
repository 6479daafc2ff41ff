"""Paper mode's inner loop (Adam on the ADE risk, sampling/adam.py) fused into one C kernel.

The eager path spends its time in a dozen memory passes over [A,S,T,2] tensors per Adam
step. Here one agent's proposals (S*T*2 numbers, a few KiB) stay in the L1 cache for all
its steps, and each step makes one pass over them: the same arithmetic as the eager path
(nearest centre kept exact with the same Hamerly bounds and slack, hand-written gradient,
torch.optim.Adam's update, best iterate kept), so the same iterates up to float rounding
(tests check it against the eager path and the per-agent autograd loop in float64).
Proposals with zero weight (padding) are skipped: they add nothing to the risk or gradient.

Agents are independent, so blocks of agents run on torch.get_num_threads() Python threads
(ctypes releases the GIL during the call). Only ADE with one level (the paper's risk) on
CPU float32/float64 tensors is fused; everything else stays on the eager path.
"""

from __future__ import annotations

import ctypes
from concurrent.futures import ThreadPoolExecutor

import torch

from sampling.native import Built, load

BLOCK_AGENTS = 64  # agents per call: enough work per call, enough calls to balance threads

_SOURCE = r"""
#include <stdlib.h>
#include <tgmath.h>  /* sqrt in the precision of its argument */
#include <string.h>

/* Trajectories are planar here, [2][T] (all x, then all y), so that loops over time are
   contiguous and vectorise. */

/* ADE from proposal ys [2*T] to each of the k centres c [k][2*T]: nearest and second. */
static void nearest_two_SUFFIX(const REAL *restrict ys, const REAL *restrict c, long k,
                               long t, REAL inv_t, int *assign, REAL *upper, REAL *lower) {
    REAL best = INFINITY, second = INFINITY;
    int arg = 0;
    for (long j = 0; j < k; j++) {
        const REAL *cj = c + j * 2 * t;
        REAL sum = 0;
        for (long i = 0; i < t; i++) {
            REAL dx = cj[i] - ys[i], dy = cj[t + i] - ys[t + i];
            sum += sqrt(dx * dx + dy * dy);
        }
        REAL d = sum * inv_t;
        if (d < best) { second = best; best = d; arg = (int)j; }
        else if (d < second) second = d;
    }
    *assign = arg; *upper = best; *lower = second;
}

/* Agents [a0, a1): `steps` Adam steps on sum_s w_s min_j ADE(y_s, c_j) from c0; writes the
   returned iterate (best seen if keep_best, else the last) and its risk. y [A][S][2*T],
   w [A][S], c0 and out_c [A][k][2*T]. Returns 0, or -1 when out of memory. */
int adam_ade_SUFFIX(long a0, long a1, long s_count, long k, long t,
                    const REAL *y, const REAL *w, const REAL *c0, REAL *out_c, REAL *out_r,
                    long steps, double lr, double beta1, double beta2, double eps,
                    double slack, int keep_best) {
    const long n = 2 * t, kn = k * n;
    const REAL inv_t = (REAL)(1.0 / (double)t);
    REAL *c = malloc(sizeof(REAL) * (5 * kn + k + 2 * s_count + 3 * t));
    int *assign = malloc(sizeof(int) * s_count);
    if (!c || !assign) { free(c); free(assign); return -1; }
    REAL *m = c + kn, *v = m + kn, *g = v + kn, *prev = g + kn, *delta = prev + kn;
    REAL *upper = delta + k, *lower = upper + s_count, *dist = lower + s_count;
    REAL *dx = dist + t, *dy = dx + t;
    for (long a = a0; a < a1; a++) {
        const REAL *ya = y + a * s_count * n, *wa = w + a * s_count;
        REAL *best_c = out_c + a * kn;
        memcpy(c, c0 + a * kn, sizeof(REAL) * kn);
        memcpy(best_c, c, sizeof(REAL) * kn);
        memset(m, 0, sizeof(REAL) * 2 * kn);  /* m and v */
        REAL best_r = INFINITY;
        for (long s = 0; s < s_count; s++)
            if (wa[s] > 0) nearest_two_SUFFIX(ya + s * n, c, k, t, inv_t, assign + s,
                                              upper + s, lower + s);
        for (long step = 0; step <= steps; step++) {
            REAL r = 0;
            memset(g, 0, sizeof(REAL) * kn);
            for (long s = 0; s < s_count; s++) {
                if (!(wa[s] > 0)) continue;
                const REAL *restrict ys = ya + s * n;
                if (upper[s] > lower[s] - (REAL)slack)
                    nearest_two_SUFFIX(ys, c, k, t, inv_t, assign + s, upper + s, lower + s);
                const REAL *restrict cj = c + assign[s] * n;
                REAL *restrict gj = g + assign[s] * n;
                REAL sum = 0;
                for (long i = 0; i < t; i++) {
                    dx[i] = cj[i] - ys[i];
                    dy[i] = cj[t + i] - ys[t + i];
                    dist[i] = sqrt(dx[i] * dx[i] + dy[i] * dy[i]);
                    sum += dist[i];
                }
                REAL loss = sum * inv_t, scale = wa[s] * inv_t;
                upper[s] = loss;
                r += wa[s] * loss;
                /* d ADE / d c_t = (c_t - y_t) / (T ||c_t - y_t||); 0 at a zero distance. */
                for (long i = 0; i < t; i++) {
                    REAL f = scale / (dist[i] > (REAL)1e-12 ? dist[i] : (REAL)1e-12);
                    gj[i] += dx[i] * f;
                    gj[t + i] += dy[i] * f;
                }
            }
            if (!keep_best || r < best_r) {
                best_r = r;
                memcpy(best_c, c, sizeof(REAL) * kn);
            }
            if (step == steps) break;
            /* torch.optim.Adam (no weight decay, no amsgrad), step number step + 1. */
            const double bias1 = 1.0 - pow(beta1, (double)(step + 1));
            const REAL bias2_sqrt = (REAL)sqrt(1.0 - pow(beta2, (double)(step + 1)));
            const REAL step_size = (REAL)(-lr / bias1);
            memcpy(prev, c, sizeof(REAL) * kn);
            for (long i = 0; i < kn; i++) {
                m[i] += (REAL)(1.0 - beta1) * (g[i] - m[i]);
                v[i] = v[i] * (REAL)beta2 + (REAL)(1.0 - beta2) * g[i] * g[i];
                c[i] += step_size * (m[i] / (sqrt(v[i]) / bias2_sqrt + (REAL)eps));
            }
            /* Loosen the bounds by how far (ADE) each centre moved. */
            REAL moved_max = 0;
            for (long j = 0; j < k; j++) {
                REAL sum = 0;
                for (long i = 0; i < t; i++) {
                    REAL ex = c[j * n + i] - prev[j * n + i];
                    REAL ey = c[j * n + t + i] - prev[j * n + t + i];
                    sum += sqrt(ex * ex + ey * ey);
                }
                delta[j] = sum * inv_t;
                if (delta[j] > moved_max) moved_max = delta[j];
            }
            for (long s = 0; s < s_count; s++) {
                upper[s] += delta[assign[s]];
                lower[s] -= moved_max;
            }
        }
        out_r[a] = best_r;
    }
    free(c); free(assign);
    return 0;
}
"""

_TYPES = {torch.float32: ("float", "f32"), torch.float64: ("double", "f64")}
SOURCE = "\n".join(
    _SOURCE.replace("REAL", real).replace("SUFFIX", suffix) for real, suffix in _TYPES.values()
)


def build(rebuild: bool = False) -> Built:
    """The compiled kernel (built on first use in this process, or again if rebuild), or
    lib=None after a warning when it cannot be built."""
    built = load("adam_ade", SOURCE, rebuild)
    if built.lib is not None and not getattr(built.lib, "_typed", False):
        for _, suffix in _TYPES.values():
            fn = getattr(built.lib, f"adam_ade_{suffix}")
            fn.restype = ctypes.c_int
            fn.argtypes = [ctypes.c_long] * 5 + [ctypes.c_void_p] * 5 + [ctypes.c_long]
            fn.argtypes += [ctypes.c_double] * 5 + [ctypes.c_int]
        built.lib._typed = True
    return built


def supported(traj: torch.Tensor, centres: torch.Tensor) -> bool:
    return (
        traj.device.type == "cpu"
        and traj.dtype in _TYPES
        and centres.dtype == traj.dtype
        and traj.shape[1] < 2**31
    )


def adam_ade(
    lib: ctypes.CDLL,
    traj: torch.Tensor,
    weight: torch.Tensor,
    centres: torch.Tensor,
    steps: int,
    lr: float,
    keep_best: bool,
    slack: float,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
    threads: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """adam_refine for ADE at one level (sampling/adam.py), fused: (centres, risk [A])."""
    # Planar [.., 2, T] copies: the kernel's time loops are then contiguous.
    y = traj.transpose(2, 3).contiguous()
    w = weight.to(traj.dtype).contiguous()
    c0 = centres.detach().transpose(2, 3).contiguous()
    a, s, _, t = y.shape
    k = c0.shape[1]
    out_c, out_r = torch.empty_like(c0), torch.empty(a, dtype=y.dtype)
    fn = getattr(lib, f"adam_ade_{_TYPES[y.dtype][1]}")
    ptrs = [x.data_ptr() for x in (y, w, c0, out_c, out_r)]

    def run(start: int) -> int:
        stop = min(a, start + BLOCK_AGENTS)
        return fn(start, stop, s, k, t, *ptrs, steps, lr, *betas, eps, slack, int(keep_best))

    threads = threads or torch.get_num_threads()
    starts = range(0, a, BLOCK_AGENTS)
    if threads <= 1 or a <= BLOCK_AGENTS:
        codes = [run(i) for i in starts]
    else:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            codes = list(pool.map(run, starts))
    if any(codes):
        raise MemoryError("adam_ade kernel could not allocate its workspace")
    return out_c.transpose(2, 3).contiguous(), out_r
