"""Vectorised vehicle simulation on the lane graph (fine time step, IDM car following).

One `step` function advances any set of vehicles against a view of the other
vehicles. The scene simulation steps all vehicles against themselves; the
oracle steps many copies of one target against the recorded other vehicles.
Every random choice (route at the commit point, lane change, speed change,
release from a stop line) is a memoryless draw from the current state, so a
re-simulation from a recorded state samples the true future distribution.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from data.synthetic.lane_graph import LaneGraph
from data.synthetic.roads import STOP_BEFORE_END

DT = 0.1  # simulation step (s); key frames every 5 steps (2 Hz)
STEPS_PER_FRAME = 5
COMMIT_BASE = 4.0  # route chosen when the lane end is closer than BASE + TIME * v metres
COMMIT_TIME = 0.5
JUNCTION_SPEED = 8.0  # undecided drivers approach a junction with a choice at most this fast
APPROACH_DECEL = 2.0  # comfortable deceleration towards a curve speed (m/s^2)
LANE_CHANGE_RATE = 0.08  # per second, on multi-lane roads
SPEED_EVENT_RATE = 0.12  # per second: the driver picks a new target speed
STOP_RELEASE_RATE = 0.7  # per second once stopped at a stop line (mean dwell ~1.4 s)
MAX_DECEL = 8.0
# Drivers wander within their lane, so a lane centre is a strong but not an exact prior,
# as on real roads: the lateral offset from the centre line is an Ornstein-Uhlenbeck
# process (per-vehicle std and correlation time, drawn at spawn) followed through a
# first-order lag, which keeps the path smooth: a raw OU path is rough, and the heading
# (the direction of motion) would jitter by several degrees.
WANDER_STD = (0.1, 0.5)  # m, per-vehicle stationary std of the lateral offset
WANDER_TAU = (3.0, 8.0)  # s, per-vehicle correlation time of the OU process
WANDER_LAG = 1.0  # s, time constant of the lag
WANDER_MAX = 1.0  # m: offsets are clipped here, so boxes stay well inside their lane


@dataclass
class Vehicles:
    """Per-vehicle simulation state (all arrays of the same length)."""

    lane: np.ndarray  # int
    s: np.ndarray  # distance along the lane
    v: np.ndarray
    v0_base: np.ndarray  # the driver's usual desired speed
    v0: np.ndarray  # the current desired speed (changes at speed events)
    a_max: np.ndarray
    b_comf: np.ndarray
    headway: np.ndarray
    length: np.ndarray
    nxt: np.ndarray  # int: next lane once chosen, else -1
    stop_state: np.ndarray  # int: 0 before the stop line, 1 stopped, 2 released
    lc_to: np.ndarray  # int: lane being changed into, else -1
    lc_t: np.ndarray
    lc_dur: np.ndarray
    ident: np.ndarray  # int: which recorded vehicle this is (to ignore itself)
    group: np.ndarray  # int: vehicles only meet vehicles of the same group
    lat: np.ndarray  # lateral offset from the lane centre (m, positive to the left)
    lat_drive: np.ndarray  # the OU process the offset lags behind (m)
    lat_std: np.ndarray  # the offset's stationary std (m)
    lat_tau: np.ndarray  # the OU correlation time (s)

    def copy(self) -> Vehicles:
        return Vehicles(**{f.name: getattr(self, f.name).copy() for f in fields(self)})

    def take(self, idx: np.ndarray) -> Vehicles:
        return Vehicles(**{f.name: getattr(self, f.name)[idx].copy() for f in fields(self)})


def positions(g: LaneGraph, veh: Vehicles) -> tuple[np.ndarray, np.ndarray]:
    """xy [n, 2] and lane heading [n], blending lanes during a lane change, with each
    vehicle's lateral wander (to the left of its lane heading)."""
    xy, yaw = g.pose(veh.lane, veh.s)
    changing = veh.lc_to >= 0
    if changing.any():
        w = np.clip(veh.lc_t[changing] / veh.lc_dur[changing], 0, 1)
        w = (3 * w**2 - 2 * w**3)[:, None]
        xy2, _ = g.pose(veh.lc_to[changing], veh.s[changing])
        xy[changing] = (1 - w) * xy[changing] + w * xy2
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], axis=-1)
    return xy + veh.lat[:, None] * normal, yaw


def wander_drive_std(lat_std: np.ndarray, lat_tau: np.ndarray) -> np.ndarray:
    """Std of the OU drive whose lagged output has std `lat_std`: a lag of time constant
    WANDER_LAG keeps tau / (tau + lag) of an OU process's variance."""
    return lat_std * np.sqrt((lat_tau + WANDER_LAG) / lat_tau)


def wander(veh: Vehicles, noise: np.ndarray, dt: float = DT) -> None:
    """One step of the lateral offsets: an exact OU step of the drive (noise: standard
    normals), then the lag towards it."""
    decay = np.exp(-dt / veh.lat_tau)
    drive_std = wander_drive_std(veh.lat_std, veh.lat_tau)
    veh.lat_drive = veh.lat_drive * decay + drive_std * np.sqrt(1.0 - decay**2) * noise
    veh.lat = veh.lat + (veh.lat_drive - veh.lat) * (1.0 - np.exp(-dt / WANDER_LAG))
    np.clip(veh.lat, -WANDER_MAX, WANDER_MAX, out=veh.lat)


def _next2(g: LaneGraph, nxt: np.ndarray) -> np.ndarray:
    """The lane after a chosen connector (connectors have exactly one successor)."""
    ok = nxt >= 0
    out = -np.ones_like(nxt)
    out[ok] = np.where(g.is_connector[nxt[ok]], g.succ[nxt[ok], 0], -1)
    return out


KEY_SPAN = 1e4  # sort key stride per (group, lane); lanes are far shorter than this


@dataclass
class Occupancy:
    """Vehicles as sorted (group, lane, s) entries, for leader look-ups by binary search.

    A vehicle changing lanes occupies both lanes. Groups keep separate worlds apart
    (scenes simulated together, or the replayed moments of different oracle targets).
    """

    key: np.ndarray  # [E + 1] sorted, last entry +inf
    lane_key: np.ndarray  # [E + 1] group * n_lanes + lane (-1 for the sentinel)
    s: np.ndarray
    v: np.ndarray
    length: np.ndarray
    ident: np.ndarray


def occupancy(n_lanes: int, lane, s, v, length, lc_to, ident, group) -> Occupancy:
    changing = lc_to >= 0
    lanes = np.concatenate([lane, lc_to[changing]])
    groups = np.concatenate([group, group[changing]])
    lk = groups * n_lanes + lanes
    ss = np.concatenate([s, s[changing]])
    key = lk * KEY_SPAN + ss
    order = np.argsort(key, kind="stable")

    def pick(x, fill):
        return np.concatenate([x[order], [fill]])

    return Occupancy(
        key=pick(key, np.inf),
        lane_key=pick(lk, -1),
        s=pick(ss, 0.0),
        v=pick(np.concatenate([v, v[changing]]), 0.0),
        length=pick(np.concatenate([length, length[changing]]), 0.0),
        ident=pick(np.concatenate([ident, ident[changing]]), -1),
    )


def _first_on(occ: Occupancy, lane_key: np.ndarray, s_from: np.ndarray, own: np.ndarray):
    """Index of the first entry on lane_key strictly beyond s_from that is not `own` (or -1)."""
    idx = np.searchsorted(occ.key, lane_key * KEY_SPAN + s_from, side="right")
    idx = np.where(occ.ident[idx] == own, idx + 1, idx)
    idx = np.minimum(idx, len(occ.key) - 1)
    return np.where(occ.lane_key[idx] == lane_key, idx, -1)


def _leader(g: LaneGraph, veh: Vehicles, occ: Occupancy) -> tuple[np.ndarray, np.ndarray]:
    """Bumper gap to and speed of the nearest vehicle ahead along each vehicle's path."""
    n_lanes = len(g.length)
    base = veh.group * n_lanes
    L = g.length[veh.lane]
    nxt2 = _next2(g, veh.nxt)
    nxt_len = np.where(veh.nxt >= 0, g.length[np.maximum(veh.nxt, 0)], 0.0)
    best_gap = np.full(len(veh.lane), np.inf)
    best_v = np.zeros(len(veh.lane))
    queries = (
        (veh.lane, veh.s, -veh.s),
        (veh.lc_to, veh.s, -veh.s),
        (veh.nxt, np.full_like(veh.s, -1.0), L - veh.s),
        (nxt2, np.full_like(veh.s, -1.0), L - veh.s + nxt_len),
    )
    for lane, s_from, offset in queries:
        idx = _first_on(occ, np.where(lane >= 0, base + lane, -2), s_from, veh.ident)
        ok = (idx >= 0) & (lane >= 0)
        gap = np.where(ok, offset + occ.s[idx] - (occ.length[idx] + veh.length) / 2, np.inf)
        better = gap < best_gap
        best_gap = np.where(better, gap, best_gap)
        best_v = np.where(better, occ.v[idx], best_v)
    return best_gap, best_v


def step(g: LaneGraph, veh: Vehicles, others: Occupancy, rng: np.random.Generator) -> None:
    """Advance `veh` by DT in place; `others` are the vehicles as they were at the step start."""
    n = len(veh.lane)
    if n == 0:
        return
    u = rng.random((n, 6))
    wander(veh, rng.standard_normal(n))
    L = g.length[veh.lane]
    on_road = ~g.is_connector[veh.lane]
    in_lc = veh.lc_to >= 0

    # Route choice: when the lane end comes within the commit distance.
    commit = on_road & (veh.nxt < 0) & ~in_lc & (L - veh.s < COMMIT_BASE + COMMIT_TIME * veh.v)
    if commit.any():
        idx = np.flatnonzero(commit)
        choice = (u[idx, 0][:, None] > g.succ_cum[veh.lane[idx]]).sum(1)
        veh.nxt[idx] = g.succ[veh.lane[idx], choice]

    # Desired speed: the driver's target, capped in and before curves.
    vdes = veh.v0.copy()
    conn = ~on_road
    vdes[conn] = np.minimum(vdes[conn], g.v_curve[veh.lane[conn]])
    undecided = on_road & (veh.nxt < 0) & g.has_choice[veh.lane]
    remain = np.maximum(L - veh.s, 0.0)
    vdes[undecided] = np.minimum(
        vdes[undecided], np.sqrt(JUNCTION_SPEED**2 + 2 * APPROACH_DECEL * remain[undecided])
    )
    ahead = on_road & (veh.nxt >= 0)
    vc = g.v_curve[veh.nxt[ahead]]
    vdes[ahead] = np.minimum(
        vdes[ahead], np.sqrt(vc**2 + 2 * APPROACH_DECEL * (L[ahead] - veh.s[ahead]))
    )
    vdes = np.maximum(vdes, 0.5)

    # Car following (IDM) against the leader or the stop line, whichever is closer.
    gap, v_lead = _leader(g, veh, others)
    at_stop = on_road & g.stop[veh.lane] & (veh.stop_state == 0)
    stop_gap = L - STOP_BEFORE_END - veh.s - veh.length / 2
    use_stop = at_stop & (stop_gap > -1.0) & (stop_gap < gap)
    gap = np.where(use_stop, np.maximum(stop_gap, 0.05), gap)
    v_lead = np.where(use_stop, 0.0, v_lead)
    v = veh.v
    s_star = 2.0 + np.maximum(
        0.0, v * veh.headway + v * (v - v_lead) / (2 * np.sqrt(veh.a_max * veh.b_comf))
    )
    acc = veh.a_max * (1 - (v / vdes) ** 4 - (s_star / np.maximum(gap, 0.05)) ** 2)
    acc = np.clip(acc, -MAX_DECEL, veh.a_max)
    v_new = np.maximum(v + acc * DT, 0.0)

    # Stop lines: come to rest, then leave at a constant rate (memoryless dwell).
    arrived = use_stop & (v_new < 0.3) & (stop_gap < 3.0)
    veh.stop_state[arrived] = 1
    stopped = veh.stop_state == 1
    v_new[stopped] = 0.0
    release = stopped & (u[:, 1] < STOP_RELEASE_RATE * DT)
    veh.stop_state[release] = 2
    veh.v = v_new
    veh.s = veh.s + v_new * DT

    # Speed events: a new desired speed (slow down, back to usual, or a bit faster).
    event = u[:, 2] < SPEED_EVENT_RATE * DT
    if event.any():
        r = u[event, 3]
        factor = np.where(
            r < 0.35,
            1.0,
            np.where(r < 0.6, 0.3 + 0.3 * u[event, 4] / 0.999, 0.8 + 0.4 * u[event, 4]),
        )
        veh.v0[event] = veh.v0_base[event] * factor

    # Lane changes: start on multi-lane roads with room to finish before the commit point.
    veh.lc_t[in_lc] += DT
    done = in_lc & (veh.lc_t >= veh.lc_dur)
    veh.lane[done] = veh.lc_to[done]
    veh.lc_to[done] = -1
    room = L - veh.s > COMMIT_BASE + COMMIT_TIME * veh.v + 6.0 * veh.v + 10.0
    has_nb = (g.left[veh.lane] >= 0) | (g.right[veh.lane] >= 0)
    start = (
        on_road
        & ~in_lc
        & (veh.nxt < 0)
        & room
        & has_nb
        & (veh.v > 3.0)
        & (u[:, 5] < LANE_CHANGE_RATE * DT)
    )
    if start.any():
        idx = np.flatnonzero(start)
        left, right = g.left[veh.lane[idx]], g.right[veh.lane[idx]]
        go_left = (right < 0) | ((left >= 0) & (u[idx, 4] < 0.5))
        veh.lc_to[idx] = np.where(go_left, left, right)
        veh.lc_t[idx] = 0.0
        veh.lc_dur[idx] = 3.0 + 2.0 * u[idx, 3]

    _advance_lanes(g, veh, rng)


def _advance_lanes(g: LaneGraph, veh: Vehicles, rng: np.random.Generator) -> None:
    for _ in range(3):
        over = veh.s >= g.length[veh.lane]
        if not over.any():
            return
        idx = np.flatnonzero(over)
        # A lane change still running at the lane end snaps to the target lane.
        lc = idx[veh.lc_to[idx] >= 0]
        veh.lane[lc] = veh.lc_to[lc]
        veh.lc_to[lc] = -1
        undecided = idx[veh.nxt[idx] < 0]
        if len(undecided):
            choice = (rng.random(len(undecided))[:, None] > g.succ_cum[veh.lane[undecided]]).sum(1)
            veh.nxt[undecided] = g.succ[veh.lane[undecided], choice]
        veh.s[idx] -= g.length[veh.lane[idx]]
        veh.lane[idx] = veh.nxt[idx]
        conn = g.is_connector[veh.lane[idx]]
        veh.nxt[idx] = np.where(conn, g.succ[veh.lane[idx], 0], -1)
        veh.stop_state[idx] = 0


def own_occupancy(g: LaneGraph, veh: Vehicles) -> Occupancy:
    return occupancy(
        len(g.length), veh.lane, veh.s, veh.v, veh.length, veh.lc_to, veh.ident, veh.group
    )
