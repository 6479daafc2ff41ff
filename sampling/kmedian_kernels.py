"""Numba CPU kernel of the k-median solver (sampling/kmedian.py) on the ADE risk.

`kmedian_ade(traj, weight, k, levels, start, stride, max_iter, tol, slack)`
-> (centres [A,k,T,2], risk [A], init_risk [A], masses [A,k] or None, rounds [A]): CPU
float32/float64 tensors traj [A,S,T,2], weight [A,S] (0 = padding), levels ((size, omega),
...) ascending, start [A,k,T,2] or None for the greedy facility-location start. The same
definitions as kmedian.py's torch path (greedy on the strided pairwise ADE, ties to the
lower index; exact nearest centre per level; one Weiszfeld step per round with Vardi-Zhang;
relocation; tol; best iterate), equal to it in float64 up to summation order. The nearest
centre is searched only where a proposal's exact loss is not `slack` below the least lower
bound of the other centres (Elkan's bounds, one per centre and proposal), and then only over
the centres whose bound allows. masses: the cell masses of the returned centres at the level
of size k (None without one). rounds: the rounds each agent ran.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from sampling.numba_compile import FASTMATH, NoAliasCompiler
from sampling.numba_threads import run_blocks
from sampling.types import SamplingError

COINCIDENT = 1e-6  # metres, as kmedian_torch.COINCIDENT
# Rows of the per-proposal workspace `vs`.
WEIGHT, COST, NEAREST = range(3)
# Rows of the per-centre workspace `kv`.
SCRATCH, USED, MASS, BEST_MASS = range(4)
# The proposal and centre rows and the Weiszfeld sums are zero-padded to a multiple of this
# many steps: the loss pass then runs whole iterations of its vector loop (2 x 8 lanes);
# 12 steps ran 3 iterations of its 4-lane remainder. A padded step has d = 0 and adds 0.
STEP_ALIGN = 16


@njit(cache=True, fastmath=FASTMATH, error_model="numpy", inline="always")
def _ade(c, j, ys, s, t):
    """Sum over steps of ||c_j - y_s|| (planar [., 2, T] rows; y may be centres too)."""
    total = ys.dtype.type(0)
    for i in range(t):
        dx = c[j, 0, i] - ys[s, 0, i]
        dy = c[j, 1, i] - ys[s, 1, i]
        total += np.sqrt(dx * dx + dy * dy)
    return total


@njit(cache=True, fastmath=FASTMATH, error_model="numpy", inline="always")
def _loss_sums(c, j, ys, s, width, wl, coincident, sums):
    """_ade(c, j, ys, s, .) over all `width` (padded) steps, and proposal s's Weiszfeld terms
    for centre j, with weight wl, added into centre j's rows of the planar sums (x/d, y/d,
    1/d, coincident weight). With -wl it takes them out again (to rounding)."""
    zero = ys.dtype.type(0)
    sum_x, sum_y, sum_inv, sum_co = sums
    total = zero
    for i in range(width):
        dx = c[j, 0, i] - ys[s, 0, i]
        dy = c[j, 1, i] - ys[s, 1, i]
        d = np.sqrt(dx * dx + dy * dy)
        total += d
        far = d > coincident
        inv = wl / d if far else zero
        sum_x[j, i] += inv * ys[s, 0, i]
        sum_y[j, i] += inv * ys[s, 1, i]
        sum_inv[j, i] += inv
        sum_co[j, i] += zero if far else wl
    return total


@njit(cache=True, fastmath=FASTMATH, error_model="numpy", pipeline_class=NoAliasCompiler)
def _greedy(yt, vs, n, t, k, stride, table, picks, rows, before):
    """Greedy facility location on the pairwise ADE over every stride-th step (yt [2,T,S]
    proposal-minor, first n valid; weights vs[WEIGHT]): k picks into `picks`, each lowering
    sum_s w_s min_j d_sj the most, ties to the lower index. After pick 0 the gains
    sum_i w_i max(0, nearest_i - d_ij) are updated only where a nearest pick changed
    (rows [S] int, before [S]: scratch)."""
    zero = vs.dtype.type(0)
    first = stride - 1 if stride > 1 else 0
    step = stride if stride > 1 else 1
    inv_m = vs.dtype.type(1.0 / len(range(first, t, step)))
    last = first + (t - 1 - first) // step * step  # the last strided step
    for j in range(n):
        vs[COST, j] = zero
    for i in range(n):
        if first < last:  # one strided step: the pass below starts from nothing
            for j in range(n):
                table[i, j] = zero
        for q in range(first, last, step):
            xi = yt[0, q, i]
            yi = yt[1, q, i]
            for j in range(n):
                dx = yt[0, q, j] - xi
                dy = yt[1, q, j] - yi
                table[i, j] += np.sqrt(dx * dx + dy * dy)
        # The last step with the mean, and proposal i's share of every candidate's cost as
        # pick 0 (a row update, not a reduction per row), in the same pass.
        xi = yt[0, last, i]
        yi = yt[1, last, i]
        wi = vs[WEIGHT, i]
        for j in range(n):
            dx = yt[0, last, j] - xi
            dy = yt[1, last, j] - yi
            d = ((table[i, j] if first < last else zero) + np.sqrt(dx * dx + dy * dy)) * inv_m
            table[i, j] = d
            vs[COST, j] += wi * d
    arg = 0
    low = vs[COST, 0]
    for j in range(1, n):  # conditional moves, not branches
        cost = vs[COST, j]
        arg = j if cost < low else arg
        low = cost if cost < low else low
    picks[0] = arg
    if k == 1:
        return
    for i in range(n):
        vs[NEAREST, i] = table[arg, i]
    for j in range(n):
        vs[COST, j] = zero  # now the gain of candidate j
    for i in range(n):  # proposal i's share of every gain: a row update
        ni = vs[NEAREST, i]
        wi = vs[WEIGHT, i]
        for j in range(n):
            cut = ni - table[i, j]
            vs[COST, j] += wi * (cut if cut > zero else zero)
    closed = vs.dtype.type(-1e30)  # a picked candidate is closed for good
    vs[COST, arg] = closed
    for p in range(1, k):
        arg = 0
        high = vs[COST, 0]
        for j in range(1, n):
            gain = vs[COST, j]
            arg = j if gain > high else arg
            high = gain if gain > high else high
        picks[p] = arg
        vs[COST, arg] = closed
        if p == k - 1:
            break
        # The proposals the new pick is nearer to, listed without a branch (which one is
        # nearer is a coin toss to the branch predictor), then their gain updates.
        changed = 0
        for i in range(n):
            was = vs[NEAREST, i]
            now = table[arg, i]
            rows[changed] = i
            before[changed] = was
            changed += 1 if now < was else 0
            vs[NEAREST, i] = now if now < was else was
        for u in range(changed):
            i = rows[u]
            was = before[u]
            now = vs[NEAREST, i]
            wi = vs[WEIGHT, i]
            # max(0, now - d) - max(0, was - d) = max(now, min(d, was)) - was
            for j in range(n):
                d = table[i, j] if table[i, j] < was else was
                vs[COST, j] += wi * ((d if d > now else now) - was)


@njit(cache=True, fastmath=FASTMATH, error_model="numpy", pipeline_class=NoAliasCompiler)
def _assign_all(yt, n, c, t, level_size, assign, runner_up, lower, acc, best, second, arg):
    """Exact nearest and second-nearest centre (ADE, ties to the lower index) of every
    proposal at every level into assign and runner_up, and every distance into lower,
    vectorised over proposals."""
    inv_t = acc.dtype.type(1.0 / t)
    inf = acc.dtype.type(np.inf)
    for s in range(n):
        best[s] = inf
        second[s] = inf
        arg[s] = np.int32(0)
    nlev = level_size.shape[0]
    level = 0
    for j in range(level_size[nlev - 1]):
        for s in range(n):
            acc[s] = 0
        for i in range(t):
            cx = c[j, 0, i]
            cy = c[j, 1, i]
            for s in range(n):
                dx = yt[0, i, s] - cx
                dy = yt[1, i, s] - cy
                acc[s] += np.sqrt(dx * dx + dy * dy)
        j32 = np.int32(j)
        for s in range(n):  # every value loaded first: selects, not (slow) masked stores
            d = acc[s] * inv_t
            lower[j, s] = d
            b = best[s]
            sc = second[s]
            a = arg[s]
            closer = d < b
            second[s] = b if closer else (d if d < sc else sc)
            arg[s] = j32 if closer else a
            best[s] = d if closer else b
        while level < nlev and level_size[level] == j + 1:
            for s in range(n):
                assign[level, s] = arg[s]
                runner_up[level, s] = second[s]
            level += 1


@njit(cache=True, fastmath=FASTMATH, error_model="numpy", pipeline_class=NoAliasCompiler)
def _lloyd(ys, yt, n, c, level_size, level_omega, ints, floats, assign, runner_up, lower, vs, cs,
           sums, kv, acc, best, second, arg):  # fmt: skip
    """Lloyd/Weiszfeld rounds from centres c [k,2,W] (W: T zero-padded) until the relative
    improvement is <= tol or max_iter rounds; the best iterate goes to cs[0], its cell masses
    to kv[BEST_MASS]. sums: the Weiszfeld sums, 4 planar [k,W] arrays (_loss_sums).
    Returns (best risk, start risk, rounds)."""
    k, t, width = c.shape[0], yt.shape[1], c.shape[2]
    nlev = level_size.shape[0]
    mass_level, max_iter = ints[0], ints[2]
    tol = floats[0]
    zero = vs.dtype.type(0)
    one = vs.dtype.type(1)
    tiny = vs.dtype.type(1e-30)
    inv_t = vs.dtype.type(1.0 / t)
    slack = vs.dtype.type(floats[1])
    coincident = vs.dtype.type(COINCIDENT)
    inf = vs.dtype.type(np.inf)
    sum_x, sum_y, sum_inv, sum_co = sums
    flat_c = c.reshape(c.size)
    flat_cs = cs.reshape((2, c.size))
    _assign_all(yt, n, c, t, level_size, assign, runner_up, lower, acc, best, second, arg)
    best_r = np.inf
    init_r = zero
    prev = np.inf
    it = 0
    while True:
        for j in range(k):
            kv[USED, j] = zero
            kv[MASS, j] = zero
        for row in sums:
            row[:] = zero
        for s in range(n):
            vs[COST, s] = zero
        r = 0.0  # float64 accumulator
        for lv in range(nlev):
            size = level_size[lv]
            omega = vs.dtype.type(level_omega[lv])
            for s in range(n):
                j = assign[lv, s]
                wl = omega * vs[WEIGHT, s]
                # The loss, and the Weiszfeld terms of the step that follows (same centres,
                # same assignment) into its centre's sums: one pass. The rare proposal whose
                # search below finds another centre takes them out again.
                loss = _loss_sums(c, j, ys, s, width, wl, coincident, sums) * inv_t
                if loss > runner_up[lv, s] - slack:
                    # Another centre may be as near (its bound fails even against the exact
                    # distance): the exact nearest, evaluating only the centres whose own
                    # lower bound does not rule them out. Every distance it compares comes
                    # from _ade: _loss_sums sums the same steps in another order, and a tie
                    # (two equal centres) must stay a tie on any CPU.
                    near = _ade(c, j, ys, s, t) * inv_t
                    lower[j, s] = near
                    arg_s = j
                    for jj in range(size):
                        if jj == j or lower[jj, s] > near + slack:
                            continue
                        d = _ade(c, jj, ys, s, t) * inv_t
                        lower[jj, s] = d
                        if d < near or (d == near and jj < arg_s):
                            near = d
                            arg_s = jj
                    second_lb = inf
                    for jj in range(size):
                        if jj != arg_s and lower[jj, s] < second_lb:
                            second_lb = lower[jj, s]
                    runner_up[lv, s] = second_lb
                    if arg_s != j:
                        _loss_sums(c, j, ys, s, width, -wl, coincident, sums)
                        j = arg_s
                        assign[lv, s] = np.int32(j)
                        loss = _loss_sums(c, j, ys, s, width, wl, coincident, sums) * inv_t
                r += wl * loss
                vs[COST, s] += wl * loss
                kv[USED, j] += wl
                if lv == mass_level:
                    kv[MASS, j] += vs[WEIGHT, s]
        rr = vs.dtype.type(r)
        if it == 0:
            init_r = rr
        if rr < best_r:
            best_r = rr
            for j in range(k):
                kv[BEST_MASS, j] = kv[MASS, j]
            for e in range(flat_c.shape[0]):
                flat_cs[0, e] = flat_c[e]
        if it == max_iter or not (prev - rr) > tol * max(abs(np.float64(rr)), 1e-12):
            break
        prev = np.float64(rr)
        for e in range(flat_c.shape[0]):
            flat_cs[1, e] = flat_c[e]
        # Weiszfeld with the Vardi-Zhang rule: a centre on a proposal moves only as far
        # as the pull of the others beats the weight sitting on it; a step no proposal
        # pulls stays.
        for j in range(k):
            total = zero
            for i in range(width):  # padded steps: no pull (den = 0), they stay at 0
                sx = sum_x[j, i]
                sy = sum_y[j, i]
                den = sum_inv[j, i]
                cx = c[j, 0, i]
                cy = c[j, 1, i]
                safe = den if den > tiny else tiny
                px = sx - den * cx
                py = sy - den * cy
                pull = np.sqrt(px * px + py * py)
                ratio = sum_co[j, i] / (pull if pull > tiny else tiny)
                stay = (ratio if ratio < one else one) if pull > 0 else one
                moves = den > 0
                nx = (one - stay) * (sx / safe) + stay * cx if moves else cx
                ny = (one - stay) * (sy / safe) + stay * cy if moves else cy
                c[j, 0, i] = nx
                c[j, 1, i] = ny
                total += np.sqrt((nx - cx) * (nx - cx) + (ny - cy) * (ny - cy))
            kv[SCRATCH, j] = total * inv_t  # how far (ADE) the centre moved
        for j in range(k):  # an unused centre jumps onto the costliest proposal
            if kv[USED, j] > 0:
                continue
            top = 0
            for s in range(1, n):
                if vs[COST, s] > vs[COST, top]:
                    top = s
            for d in range(2):
                for i in range(t):
                    c[j, d, i] = ys[top, d, i]
            vs[COST, top] = zero
            kv[SCRATCH, j] = _ade(c, j, cs[1], j, t) * inv_t
        # Each runner-up bound anew, as the least of the other centres' own bounds: tighter
        # than the last one loosened by the largest move, it leaves ~3x fewer searches.
        for lv in range(nlev):
            for s in range(n):
                runner_up[lv, s] = inf
        for j in range(k):
            moved = kv[SCRATCH, j]
            j32 = np.int32(j)
            for s in range(n):
                lower[j, s] -= moved
            for lv in range(nlev):
                if j < level_size[lv]:
                    for s in range(n):
                        other = lower[j, s] if assign[lv, s] != j32 else inf
                        runner_up[lv, s] = other if other < runner_up[lv, s] else runner_up[lv, s]
        it += 1
    return best_r, init_r, it


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy",
      pipeline_class=NoAliasCompiler)  # fmt: skip
def _solve_block(first, stop, y, w, start, has_start, level_size, level_omega, ints, floats,
                 out_c, out_r, out_r0, out_mass, out_rounds):  # fmt: skip
    """Agents [first, stop), one workspace for all of them."""
    s_count, t = y.shape[1], y.shape[2]
    k = out_c.shape[1]
    nlev = level_size.shape[0]
    dtype = y.dtype
    width = (t + STEP_ALIGN - 1) // STEP_ALIGN * STEP_ALIGN  # T and zero padding
    ys = np.zeros((s_count, 2, width), dtype)  # valid proposals, planar (x over time, y ...)
    yt = np.empty((2, t, s_count), dtype)  # the same, proposal-minor
    table = np.empty((s_count, s_count), dtype)
    vs = np.empty((3, s_count), dtype)
    acc = np.empty(s_count, dtype)
    best = np.empty(s_count, dtype)
    second = np.empty(s_count, dtype)
    c = np.zeros((k, 2, width), dtype)
    cs = np.zeros((2, k, 2, width), dtype)  # best iterate, previous centres
    # The Weiszfeld sums per centre and step: x/d, y/d, 1/d and coincident weight, each its
    # own array (the passes over them then vectorise).
    sums = (np.empty((k, width), dtype), np.empty((k, width), dtype),
            np.empty((k, width), dtype), np.empty((k, width), dtype))  # fmt: skip
    kv = np.empty((4, k), dtype)
    runner_up = np.empty((nlev, s_count), dtype)  # the least bound of the unassigned centres
    lower = np.empty((k, s_count), dtype)  # a lower bound on the ADE to each centre
    assign = np.empty((nlev, s_count), np.int32)  # (32-bit: the bound pass compares 8 at once)
    arg = np.empty(s_count, np.int32)  # (32-bit, as assign: 8 lanes in _assign_all)
    picks = np.empty(k, np.int64)
    for a in range(first, stop):
        n = np.int64(0)  # (not a literal: one compiled signature per helper)
        for s in range(s_count):
            if w[a, s] > 0:
                for i in range(t):
                    x, z = y[a, s, i, 0], y[a, s, i, 1]  # loaded once for both copies
                    ys[n, 0, i] = x
                    ys[n, 1, i] = z
                    yt[0, i, n] = x
                    yt[1, i, n] = z
                vs[WEIGHT, n] = w[a, s]
                n += 1
        if n < k:
            out_rounds[a] = -1
            continue
        if has_start:
            for j in range(k):
                for i in range(t):
                    c[j, 0, i] = start[a, j, i, 0]
                    c[j, 1, i] = start[a, j, i, 1]
        else:
            _greedy(yt, vs, n, t, k, ints[1], table, picks, arg, acc)  # arg, acc: scratch
            for j in range(k):
                for d in range(2):
                    for i in range(t):
                        c[j, d, i] = ys[picks[j], d, i]
        best_r, init_r, rounds = _lloyd(
            ys, yt, n, c, level_size, level_omega, ints, floats, assign, runner_up, lower, vs,
            cs, sums, kv, acc, best, second, arg,
        )  # fmt: skip
        for j in range(k):
            for i in range(t):
                out_c[a, j, i, 0] = cs[0, j, 0, i]
                out_c[a, j, i, 1] = cs[0, j, 1, i]
            out_mass[a, j] = kv[BEST_MASS, j]
        out_r[a] = best_r
        out_r0[a] = init_r
        out_rounds[a] = rounds


def kmedian_ade(traj, weight, k, levels, start, stride, max_iter, tol, slack):
    """See the module docstring."""
    y = traj.detach().contiguous().numpy()
    w = weight.detach().to(traj.dtype).contiguous().numpy()
    a, _, t, _ = y.shape
    kept = [(int(size), float(omega)) for size, omega in levels if omega]
    mass_level = next((i for i, (size, _) in enumerate(kept) if size == k), -1)
    has_start = start is not None
    start_np = (
        start.detach().to(traj.dtype).contiguous().numpy()
        if has_start
        else np.zeros((0, k, t, 2), y.dtype)
    )
    out_c = np.empty((a, k, t, 2), y.dtype)
    out_r, out_r0 = np.empty(a, y.dtype), np.empty(a, y.dtype)
    out_mass = np.zeros((a, k), y.dtype)
    rounds = np.zeros(a, np.int64)
    args = (
        y, w, start_np, has_start,
        np.array([size for size, _ in kept], np.int64),
        np.array([omega for _, omega in kept], np.float64),
        np.array([mass_level, stride, max_iter], np.int64),
        np.array([tol, slack], np.float64),
        out_c, out_r, out_r0, out_mass, rounds,
    )  # fmt: skip
    run_blocks(_solve_block, a, args)
    if (rounds < 0).any():
        agent = int(np.flatnonzero(rounds < 0)[0])
        raise SamplingError(f"agent {agent} has fewer than k={k} valid (non-zero weight) proposals")
    masses = torch.from_numpy(out_mass) if mass_level >= 0 else None
    return (torch.from_numpy(out_c), torch.from_numpy(out_r), torch.from_numpy(out_r0), masses,
            torch.from_numpy(rounds))  # fmt: skip
