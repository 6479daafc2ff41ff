"""Default MBRM's k-median solver (sampling/kmedian.py) fused into one C kernel.

The eager path makes a dozen memory passes over [A,S,k,T] and [A,S,T,2] tensors per Lloyd
round. Here one agent's valid proposals (S*T*2 numbers, a few KiB) are copied once into
two cache-resident layouts, planar per proposal ([S][2][T]) and proposal-minor
([2][T][S]), and the whole solve runs on them:

1. Greedy facility location, the same definition as kmedian.greedy_facility_location: the
   pairwise ADE table on every `time_stride`-th step (stride 12 at T = 12: the final
   positions only), then k picks, each lowering sum_s w_s min_j d_sj the most, ties to the
   lower index. Pick 0 takes the lowest sum_s w_s d_sj; later picks the highest gain
   sum_s w_s max(0, nearest_s - d_sj) (the same choice), with gains computed once after
   pick 0 and then updated only for the proposals whose nearest pick changed.
2. Lloyd/Weiszfeld rounds, the same as kmedian.lloyd_weiszfeld: exact nearest centre by
   ADE per level (among the first `size` centres), kept with the same Hamerly bounds and
   slack; one Weiszfeld step per centre and time step with the Vardi-Zhang rule at
   coincident points (COINCIDENT = 1e-6 m), weights omega_l * w_s summed over levels; a
   centre no proposal uses jumps onto the costliest proposal; stop when the relative
   improvement is <= tol or after max_iter steps; the best iterate is returned (never worse
   than the greedy start).

What differs from the eager path is only how the work is scheduled: full assignments run
vectorised over proposals (and replace the per-proposal refresh when more than a third of
the bounds are stale); a round's risk evaluation and the Weiszfeld sums of the step that
follows are one pass (both need each proposal's per-step distance to its assigned centre
under the same centres); padding (zero weight) is dropped before any arithmetic. Sums run
in a different order, so results equal the eager path up to rounding (tests check float64
to 1e-9; an exact tie between two centres goes to the lower index here, to topk's choice
there). The cell masses of the returned centres (the q-mass of the proposals each one wins,
ties to the earlier centre) come out of the same pass, so MBRM needs no probability pass.

Agents are independent: blocks of agents run on torch.get_num_threads() Python threads
(ctypes releases the GIL during the call). CPU float32/float64 tensors only, one library
per dtype, built by sampling/native.py on first use.
"""

from __future__ import annotations

import ctypes
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch

from sampling.native import Built, load
from sampling.types import SamplingError

BLOCK_AGENTS = 64  # agents per call: enough work per call, enough calls to balance threads
MAX_LEVELS = 16  # ordered selections have a handful of prefix levels

_SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <tgmath.h>  /* sqrt in the precision of its argument */

#define MAX_LEVELS 16
#define COINCIDENT 1e-6
#define HUGE 1e30

/* ADE from one planar proposal ys [2*T] to each of the first `count` centres c [k][2*T]. */
static void ade_to_centres_SUFFIX(const REAL *restrict ys, const REAL *restrict c, long count,
                                  long t, REAL inv_t, REAL *restrict out) {
    for (long j = 0; j < count; j++) {
        const REAL *restrict cj = c + j * 2 * t;
        REAL sum = 0;
        for (long i = 0; i < t; i++) {
            REAL dx = cj[i] - ys[i], dy = cj[t + i] - ys[t + i];
            sum += sqrt(dx * dx + dy * dy);
        }
        out[j] = sum * inv_t;
    }
}

/* Per time step, the distance d from proposal ys to its centre cj, and that proposal's
   terms of the Weiszfeld sums with weight wl: num += wl y / d and den += wl / d, or, at a
   coincident point, on += wl. Returns the sum of d over time. */
static REAL weiszfeld_sums_SUFFIX(const REAL *restrict ys, const REAL *restrict cj, long t,
                                  REAL wl, REAL *restrict nx, REAL *restrict ny,
                                  REAL *restrict dn, REAL *restrict op) {
    REAL sum = 0;
    for (long i = 0; i < t; i++) {
        const REAL dx = cj[i] - ys[i], dy = cj[t + i] - ys[t + i];
        const REAL d = sqrt(dx * dx + dy * dy);
        sum += d;
        const REAL inv = d > (REAL)COINCIDENT ? wl / d : (REAL)0;
        nx[i] += inv * ys[i];
        ny[i] += inv * ys[t + i];
        dn[i] += inv;
        op[i] += d > (REAL)COINCIDENT ? (REAL)0 : wl;
    }
    return sum;
}

/* Nearest (first minimum) and second nearest of d [size]. */
static void two_smallest_SUFFIX(const REAL *d, long size, int *assign, REAL *upper,
                                REAL *lower) {
    REAL best = INFINITY, second = INFINITY;
    int arg = 0;
    for (long j = 0; j < size; j++) {
        if (d[j] < best) { second = best; best = d[j]; arg = (int)j; }
        else if (d[j] < second) second = d[j];
    }
    *assign = arg; *upper = best; *lower = second;
}

/* gain of candidate j: sum_i w_i max(0, nearest_i - d_ij), row j of the symmetric table. */
static REAL gain_SUFFIX(const REAL *restrict row, const REAL *restrict w,
                        const REAL *restrict nearest, long n) {
    REAL sum = 0;
    for (long i = 0; i < n; i++) {
        const REAL cut = nearest[i] - row[i];
        sum += w[i] * (cut > 0 ? cut : (REAL)0);
    }
    return sum;
}

/* Greedy facility location over the n valid proposals (yt: proposal-minor [2][T][n],
   weights w [n]): writes k indices into picks. Pick 0 minimises sum_s w_s d_sj; each later
   pick maximises the gain sum_s w_s max(0, nearest_s - d_sj), the same as lowering the cost
   most (ties to the lower index). Gains are computed once after pick 0, then updated only
   for the proposals whose nearest pick changed. Workspace: table [n*n], gain, nearest [n]. */
__attribute__((optimize("finite-math-only")))  /* min/max as one instruction each */
static void greedy_SUFFIX(const REAL *yt, const REAL *w, long n, long t, long k, long stride,
                          REAL *restrict table, REAL *restrict gain, REAL *restrict nearest,
                          int *picks) {
    const long first = stride > 1 ? stride - 1 : 0, step = stride > 1 ? stride : 1;
    long m = 0;
    for (long q = first; q < t; q += step) m++;
    const REAL inv_m = (REAL)(1.0 / (double)m);
    for (long i = 0; i < n; i++) {
        REAL *restrict row = table + i * n;
        {
            const REAL *restrict qx = yt + first * n, *restrict qy = yt + (t + first) * n;
            const REAL xi = qx[i], yi = qy[i];
            for (long j = 0; j < n; j++) {
                const REAL dx = qx[j] - xi, dy = qy[j] - yi;
                row[j] = sqrt(dx * dx + dy * dy);
            }
        }
        for (long q = first + step; q < t; q += step) {
            const REAL *restrict qx = yt + q * n, *restrict qy = yt + (t + q) * n;
            const REAL xi = qx[i], yi = qy[i];
            for (long j = 0; j < n; j++) {
                const REAL dx = qx[j] - xi, dy = qy[j] - yi;
                row[j] += sqrt(dx * dx + dy * dy);
            }
        }
        REAL sum = 0;
        for (long j = 0; j < n; j++) {
            row[j] *= inv_m;
            sum += w[j] * row[j];
        }
        gain[i] = sum;  /* pick 0's cost of candidate i (the table is symmetric) */
    }
    long arg = 0;
    REAL low = gain[0];
    for (long j = 1; j < n; j++)
        if (gain[j] < low) { low = gain[j]; arg = j; }
    picks[0] = (int)arg;
    if (k == 1) return;
    memcpy(nearest, table + arg * n, sizeof(REAL) * n);
    for (long j = 0; j < n; j++) {  /* row j of the symmetric table is column j */
        const REAL *restrict row = table + j * n;
        REAL sum = 0;
        for (long i = 0; i < n; i++) {
            const REAL cut = nearest[i] - row[i];
            sum += w[i] * (cut > 0 ? cut : (REAL)0);
        }
        gain[j] = sum;
    }
    gain[arg] = -HUGE;  /* picked: closed for good (finite: see the attribute) */
    for (long p = 1; p < k; p++) {
        REAL top = gain[0];
        arg = 0;
        for (long j = 1; j < n; j++)
            if (gain[j] > top) { top = gain[j]; arg = j; }
        picks[p] = (int)arg;
        gain[arg] = -HUGE;
        if (p == k - 1) break;
        const REAL *restrict picked = table + arg * n;
        for (long i = 0; i < n; i++) {
            const REAL was = nearest[i], now = picked[i];
            if (!(now < was)) continue;
            nearest[i] = now;
            const REAL *restrict row = table + i * n;
            const REAL wi = w[i];
            /* max(0, now - d) - max(0, was - d) = max(now, min(d, was)) - was */
            for (long j = 0; j < n; j++) {
                const REAL d = row[j] < was ? row[j] : was;
                gain[j] += wi * ((d > now ? d : now) - was);
            }
        }
    }
}

/* Exact nearest and second-nearest centre (ADE, ties to the lower index) of every proposal
   at every level, vectorised over proposals: yt proposal-minor [2][T][n], centres c
   [k][2T]; level l's state sits at offset l * ld of assign, upper, lower. */
static void assign_all_SUFFIX(const REAL *restrict yt, long n, const REAL *restrict c, long t,
                              REAL inv_t, long nlev, const long *level_size, long ld,
                              int *assign, REAL *upper, REAL *lower, REAL *restrict acc,
                              REAL *restrict best, REAL *restrict second, int *restrict arg) {
    for (long s = 0; s < n; s++) { best[s] = INFINITY; second[s] = INFINITY; arg[s] = 0; }
    long l = 0;
    for (long j = 0; j < level_size[nlev - 1]; j++) {
        const REAL *cj = c + j * 2 * t;
        for (long s = 0; s < n; s++) acc[s] = 0;
        for (long i = 0; i < t; i++) {
            const REAL cx = cj[i], cy = cj[t + i];
            const REAL *restrict rx = yt + i * n, *restrict ry = yt + (t + i) * n;
            for (long s = 0; s < n; s++) {
                const REAL dx = rx[s] - cx, dy = ry[s] - cy;
                acc[s] += sqrt(dx * dx + dy * dy);
            }
        }
        for (long s = 0; s < n; s++) {
            const REAL d = acc[s] * inv_t, b = best[s];
            second[s] = d < b ? b : (d < second[s] ? d : second[s]);
            arg[s] = d < b ? (int)j : arg[s];
            best[s] = d < b ? d : b;
        }
        for (; l < nlev && level_size[l] == j + 1; l++) {
            memcpy(assign + l * ld, arg, sizeof(int) * n);
            memcpy(upper + l * ld, best, sizeof(REAL) * n);
            memcpy(lower + l * ld, second, sizeof(REAL) * n);
        }
    }
}

/* Agents [a0, a1). y [A][S][T][2] (torch layout), w [A][S] (0 = padding), level sizes and
   weights [nlev] (ascending sizes <= k, weights > 0), mass_level: the level of size k whose
   cells give the masses (-1: none). c0 [A][k][T][2], or NULL for the greedy start.
   Writes out_c [A][k][T][2], out_r, out_r0 [A], out_mass [A][k], out_rounds [A].
   Returns 0, -1 when out of memory, or -(2 + a) when agent a has fewer than k valid
   proposals. */
int kmedian_ade_SUFFIX(long a0, long a1, long s_count, long k, long t,
                       const REAL *y, const REAL *w, const REAL *c0,
                       long nlev, const long *level_size, const double *level_omega,
                       long mass_level, long stride, long max_iter, double tol,
                       long weiszfeld_iters, double slack,
                       REAL *out_c, REAL *out_r, REAL *out_r0, REAL *out_mass, long *out_rounds) {
    const long n2 = 2 * t, kn = k * n2, kt = k * t, ld = s_count;
    const REAL inv_t = (REAL)(1.0 / (double)t);
    if (nlev < 1 || nlev > MAX_LEVELS) return -1;
    size_t reals = (size_t)(2 * s_count * n2 + s_count * s_count + 6 * s_count + k
                            + 3 * kn + 4 * kt + 3 * k + 2 * nlev * s_count);
    REAL *ys = malloc(sizeof(REAL) * reals);
    int *ints = malloc(sizeof(int) * (s_count * (nlev + 2) + k));
    if (!ys || !ints) { free(ys); free(ints); return -1; }
    REAL *yt = ys + s_count * n2, *ws = yt + s_count * n2, *table = ws + s_count;
    REAL *cost = table + s_count * s_count, *nearest = cost + s_count;
    REAL *acc = nearest + s_count, *best = acc + s_count, *second = best + s_count;
    REAL *scratch = second + s_count, *c = scratch + k, *best_c = c + kn, *before = best_c + kn;
    REAL *numx = before + kn, *numy = numx + kt, *den = numy + kt, *on = den + kt;
    REAL *used = on + kt, *mass = used + k, *best_mass = mass + k;
    REAL *upper = best_mass + k, *lower = upper + nlev * ld;
    int *assign = ints, *arg = ints + nlev * ld, *picks = arg + s_count;
    int code = 0;
    for (long a = a0; a < a1 && !code; a++) {
        const REAL *ya = y + a * s_count * n2, *wa = w + a * s_count;
        /* Valid proposals only: planar per proposal (ys) and proposal-minor (yt). */
        long n = 0;
        for (long s = 0; s < s_count; s++) n += wa[s] > 0;
        if (n < k) { code = -(int)(2 + a); break; }
        for (long s = 0, v = 0; s < s_count; s++) {
            if (!(wa[s] > 0)) continue;
            REAL *row = ys + v * n2;
            for (long i = 0; i < t; i++) {
                row[i] = yt[i * n + v] = ya[s * n2 + 2 * i];
                row[t + i] = yt[(t + i) * n + v] = ya[s * n2 + 2 * i + 1];
            }
            ws[v++] = wa[s];
        }
        if (c0) {
            const REAL *ca = c0 + a * kn;
            for (long j = 0; j < k; j++)
                for (long i = 0; i < t; i++) {
                    c[j * n2 + i] = ca[j * n2 + 2 * i];
                    c[j * n2 + t + i] = ca[j * n2 + 2 * i + 1];
                }
        } else {
            greedy_SUFFIX(yt, ws, n, t, k, stride, table, cost, nearest, picks);
            for (long j = 0; j < k; j++) memcpy(c + j * n2, ys + picks[j] * n2, sizeof(REAL) * n2);
        }
        assign_all_SUFFIX(yt, n, c, t, inv_t, nlev, level_size, ld, assign, upper, lower, acc,
                          best, second, arg);
        REAL best_r = INFINITY, init_r = 0;
        double prev = INFINITY;
        long it = 0;
        for (;; it++) {
            memset(numx, 0, sizeof(REAL) * 4 * kt);  /* numx, numy, den, on */
            memset(used, 0, sizeof(REAL) * 2 * k);   /* used, mass */
            for (long s = 0; s < n; s++) cost[s] = 0;
            if (it) {  /* many stale bounds: one vectorised pass beats proposal by proposal */
                long stale = 0;
                for (long l = 0; l < nlev; l++)
                    for (long s = 0; s < n; s++)
                        stale += upper[l * ld + s] > lower[l * ld + s] - (REAL)slack;
                if (3 * stale > n * nlev)
                    assign_all_SUFFIX(yt, n, c, t, inv_t, nlev, level_size, ld, assign, upper,
                                      lower, acc, best, second, arg);
            }
            double r = 0;
            for (long l = 0; l < nlev; l++) {
                const long size = level_size[l];
                const REAL omega = (REAL)level_omega[l];
                int *al = assign + l * ld;
                REAL *ul = upper + l * ld, *ll = lower + l * ld;
                for (long s = 0; s < n; s++) {
                    const REAL *restrict yv = ys + s * n2;
                    if (ul[s] > ll[s] - (REAL)slack) {
                        ade_to_centres_SUFFIX(yv, c, size, t, inv_t, scratch);
                        two_smallest_SUFFIX(scratch, size, al + s, ul + s, ll + s);
                    }
                    const int j = al[s];
                    const REAL wl = omega * ws[s];
                    /* The loss, and the Weiszfeld sums of the step that follows (same
                       centres, same assignment): one pass. */
                    const REAL loss = weiszfeld_sums_SUFFIX(yv, c + j * n2, t, wl, numx + j * t,
                                                            numy + j * t, den + j * t,
                                                            on + j * t) * inv_t;
                    ul[s] = loss;
                    r += (double)(wl * loss);
                    cost[s] += wl * loss;
                    used[j] += wl;
                    if (l == mass_level) mass[j] += ws[s];
                }
            }
            const REAL rr = (REAL)r;
            if (it == 0) init_r = rr;
            if (rr < best_r) {
                best_r = rr;
                memcpy(best_c, c, sizeof(REAL) * kn);
                memcpy(best_mass, mass, sizeof(REAL) * k);
            }
            const double scale = fabs((double)rr) > 1e-12 ? fabs((double)rr) : 1e-12;
            const int going = (prev - (double)rr) > tol * scale;
            if (it == max_iter || !going) break;
            prev = (double)rr;
            memcpy(before, c, sizeof(REAL) * kn);
            for (long pass = 0; pass < weiszfeld_iters; pass++) {
                if (pass) {  /* further steps: the same assignment, the moved centres */
                    memset(numx, 0, sizeof(REAL) * 4 * kt);
                    for (long l = 0; l < nlev; l++) {
                        const REAL omega = (REAL)level_omega[l];
                        const int *al = assign + l * ld;
                        for (long s = 0; s < n; s++) {
                            const int j = al[s];
                            weiszfeld_sums_SUFFIX(ys + s * n2, c + j * n2, t, omega * ws[s],
                                                  numx + j * t, numy + j * t, den + j * t,
                                                  on + j * t);
                        }
                    }
                }
                /* Weiszfeld with the Vardi-Zhang rule: a centre on a proposal moves only as
                   far as the pull of the others beats the weight sitting on it. */
                for (long j = 0; j < k; j++)
                    for (long i = 0; i < t; i++) {
                        const long q = j * t + i;
                        if (!(den[q] > 0)) continue;
                        REAL *cx = c + j * n2 + i, *cy = c + j * n2 + t + i;
                        const REAL d = den[q] > (REAL)1e-30 ? den[q] : (REAL)1e-30;
                        const REAL tx = numx[q] / d, ty = numy[q] / d;
                        const REAL px = numx[q] - den[q] * *cx, py = numy[q] - den[q] * *cy;
                        const REAL pull = sqrt(px * px + py * py);
                        REAL stay = 1;
                        if (pull > 0) {
                            stay = on[q] / (pull > (REAL)1e-30 ? pull : (REAL)1e-30);
                            if (stay > 1) stay = 1;
                        }
                        *cx = (1 - stay) * tx + stay * *cx;
                        *cy = (1 - stay) * ty + stay * *cy;
                    }
            }
            /* Unused centres jump onto the costliest proposal, one after another. */
            for (long j = 0; j < k; j++) {
                if (used[j] > 0) continue;
                long top = 0;
                for (long s = 1; s < n; s++) if (cost[s] > cost[top]) top = s;
                memcpy(c + j * n2, ys + top * n2, sizeof(REAL) * n2);
                cost[top] = 0;
            }
            /* Loosen the bounds by how far (ADE) each centre moved. */
            for (long j = 0; j < k; j++) {
                REAL sum = 0;
                for (long i = 0; i < t; i++) {
                    REAL dx = c[j * n2 + i] - before[j * n2 + i];
                    REAL dy = c[j * n2 + t + i] - before[j * n2 + t + i];
                    sum += sqrt(dx * dx + dy * dy);
                }
                scratch[j] = sum * inv_t;
            }
            for (long l = 0; l < nlev; l++) {
                REAL moved_max = 0;
                for (long j = 0; j < level_size[l]; j++)
                    if (scratch[j] > moved_max) moved_max = scratch[j];
                const int *al = assign + l * ld;
                REAL *ul = upper + l * ld, *ll = lower + l * ld;
                for (long s = 0; s < n; s++) {
                    ul[s] += scratch[al[s]];
                    ll[s] -= moved_max;
                }
            }
        }
        REAL *oc = out_c + a * kn;
        for (long j = 0; j < k; j++)
            for (long i = 0; i < t; i++) {
                oc[j * n2 + 2 * i] = best_c[j * n2 + i];
                oc[j * n2 + 2 * i + 1] = best_c[j * n2 + t + i];
            }
        out_r[a] = best_r;
        out_r0[a] = init_r;
        memcpy(out_mass + a * k, best_mass, sizeof(REAL) * k);
        out_rounds[a] = it;
    }
    free(ys); free(ints);
    return code;
}
"""

_TYPES = {torch.float32: ("float", "f32"), torch.float64: ("double", "f64")}
# One library per dtype, built on first use: the vectorised loops make the compile take
# about 0.6 s per variant, and a run needs only its own.
SOURCES = {
    dtype: _SOURCE.replace("REAL", real).replace("SUFFIX", suffix)
    for dtype, (real, suffix) in _TYPES.items()
}


@dataclass
class KMedianResult:
    """centres [A,k,T,2], risk and init_risk [A] (the greedy start's), masses [A,k] (cell
    masses of the returned centres; None when no level has all k centres), rounds [A]
    (Weiszfeld steps taken)."""

    centres: torch.Tensor
    risk: torch.Tensor
    init_risk: torch.Tensor
    masses: torch.Tensor | None
    rounds: torch.Tensor


def build(rebuild: bool = False, dtype: torch.dtype = torch.float32) -> Built:
    """The compiled kernel for dtype (float32 or float64; built on first use in this process,
    or again if rebuild), or lib=None after a warning when it cannot be built."""
    suffix = _TYPES[dtype][1]
    built = load(f"kmedian_ade_{suffix}", SOURCES[dtype], rebuild)
    if built.lib is not None and not getattr(built.lib, "_typed", False):
        fn = getattr(built.lib, f"kmedian_ade_{suffix}")
        fn.restype = ctypes.c_int
        fn.argtypes = (
            [ctypes.c_long] * 5
            + [ctypes.c_void_p] * 3
            + [ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p]
            + [ctypes.c_long] * 3
            + [ctypes.c_double, ctypes.c_long, ctypes.c_double]
            + [ctypes.c_void_p] * 5
        )
        built.lib._typed = True
    return built


def supported(traj: torch.Tensor, levels, time_stride: int) -> bool:
    """Whether the kernel applies: CPU float32/64 proposals, at most MAX_LEVELS levels, and a
    greedy stride that keeps at least one time step."""
    return (
        traj.device.type == "cpu"
        and traj.dtype in _TYPES
        and traj.shape[1] < 2**31
        and 1 <= sum(1 for _, omega in levels if omega) <= MAX_LEVELS
        and time_stride <= traj.shape[2]
    )


def kmedian_ade(
    lib: ctypes.CDLL,
    traj: torch.Tensor,
    weight: torch.Tensor,
    k: int,
    levels,
    max_iter: int,
    tol: float,
    weiszfeld_iters: int,
    time_stride: int,
    slack: float,
    start: torch.Tensor | None = None,
    threads: int | None = None,
) -> KMedianResult:
    """Greedy facility location (or `start` [A,k,T,2]) + kmedian.lloyd_weiszfeld, fused.

    traj [A,S,T,2], weight [A,S] (0 = padding); levels ((size, omega), ...) ascending."""
    y = traj.contiguous()
    w = weight.to(traj.dtype).contiguous()
    c0 = None if start is None else start.to(traj.dtype).contiguous()
    a, s, t, _ = y.shape
    kept = [(int(size), float(omega)) for size, omega in levels if omega]
    sizes = (ctypes.c_long * len(kept))(*(size for size, _ in kept))
    omegas = (ctypes.c_double * len(kept))(*(omega for _, omega in kept))
    mass_level = next((i for i, (size, _) in enumerate(kept) if size == k), -1)
    out_c = torch.empty(a, k, t, 2, dtype=y.dtype)
    out_r, out_r0 = torch.empty(a, dtype=y.dtype), torch.empty(a, dtype=y.dtype)
    out_mass = torch.zeros(a, k, dtype=y.dtype)
    rounds = torch.zeros(a, dtype=torch.long)
    fn = getattr(lib, f"kmedian_ade_{_TYPES[y.dtype][1]}")
    inputs = (y.data_ptr(), w.data_ptr(), None if c0 is None else c0.data_ptr())
    outputs = [x.data_ptr() for x in (out_c, out_r, out_r0, out_mass, rounds)]

    def run(first: int) -> int:
        stop = min(a, first + BLOCK_AGENTS)
        return fn(
            first, stop, s, k, t, *inputs, len(kept), sizes, omegas, mass_level,
            time_stride, max_iter, tol, weiszfeld_iters, slack, *outputs,
        )  # fmt: skip

    threads = threads or torch.get_num_threads()
    firsts = range(0, a, BLOCK_AGENTS)
    if threads <= 1 or a <= BLOCK_AGENTS:
        codes = [run(i) for i in firsts]
    else:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            codes = list(pool.map(run, firsts))
    for code in codes:
        if code == -1:
            raise MemoryError("kmedian_ade kernel could not allocate its workspace")
        if code:
            raise SamplingError(
                f"agent {-code - 2} has fewer than k={k} valid (non-zero weight) proposals"
            )
    return KMedianResult(out_c, out_r, out_r0, out_mass if mass_level >= 0 else None, rounds)
