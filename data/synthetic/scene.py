"""One 20 s scene: spawn agents around a centre, simulate, sample 2 Hz key frames,
pick prediction targets and re-simulate their oracle futures."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from data.synthetic.lane_graph import LaneGraph
from data.synthetic.roads import RoadNetwork
from data.synthetic.traffic import (
    STEPS_PER_FRAME,
    WANDER_MAX,
    WANDER_STD,
    WANDER_TAU,
    Vehicles,
    occupancy,
    own_occupancy,
    positions,
    step,
    wander_drive_std,
)

FRAMES = 40  # key frames per scene (20 s at 2 Hz)
WARMUP_STEPS = 80  # simulated before the first key frame so traffic has settled
PAST_FRAMES = 2  # targets have at least 1 s of past
FUTURE_FRAMES = 12  # and a full 6 s future
POS_NOISE = 0.03  # annotation noise (m)
YAW_NOISE = 0.01  # (rad)

VEHICLE_TYPES = {  # category: (probability, width, length, height ranges, desired speed range)
    "vehicle.car": (0.85, (1.75, 2.0), (4.2, 4.9), (1.45, 1.8), (8.0, 16.5)),
    "vehicle.truck": (0.1, (2.3, 2.6), (6.0, 9.0), (2.6, 3.4), (6.5, 12.0)),
    "vehicle.bus.rigid": (0.05, (2.7, 3.0), (10.0, 12.0), (3.1, 3.6), (6.0, 11.0)),
}


@dataclass
class SceneTracks:
    """Everything the table writer needs about one scene."""

    map_name: str
    centre: np.ndarray  # [2]
    category: list[str]  # per agent
    attribute: list[str]
    size: np.ndarray  # [N, 3] width, length, height
    xy: np.ndarray  # [N, FRAMES, 2] annotated (noisy) box centres
    yaw: np.ndarray  # [N, FRAMES]
    targets: list[tuple[int, int]]  # (agent, frame)
    oracle: np.ndarray | None  # [A, F, 12, 2] global, noise-free, per target
    speed: np.ndarray  # [A] target speed at the prediction frame


def _spawn(
    g: LaneGraph, net: RoadNetwork, centre, radius, n, rng
) -> tuple[Vehicles, list[str], np.ndarray]:
    road = np.flatnonzero(~g.is_connector)
    mid = np.array([net.lanes[i].poses[len(net.lanes[i].poses) // 2, :2] for i in road])
    near = road[np.linalg.norm(mid - centre, axis=1) < radius]
    if len(near) == 0:
        near = road
    p = g.length[near] / g.length[near].sum()
    lanes, ss = [], []
    for _ in range(n * 20):
        if len(lanes) == n:
            break
        lane = int(rng.choice(near, p=p))
        s = float(rng.uniform(2.0, g.length[lane] - 2.0))
        if any(lane == ln and abs(s - s2) < 14.0 for ln, s2 in zip(lanes, ss)):
            continue
        lanes.append(lane)
        ss.append(s)
    n = len(lanes)
    names = list(VEHICLE_TYPES)
    cat_p = np.array([VEHICLE_TYPES[c][0] for c in names])
    cats = [names[i] for i in rng.choice(len(names), size=n, p=cat_p)]
    size = np.array([[rng.uniform(*VEHICLE_TYPES[c][k]) for k in (1, 2, 3)] for c in cats]).reshape(
        n, 3
    )
    v0 = np.array([rng.uniform(*VEHICLE_TYPES[c][4]) for c in cats])
    lat_std = rng.uniform(*WANDER_STD, n)
    lat_tau = rng.uniform(*WANDER_TAU, n)
    veh = Vehicles(
        lane=np.array(lanes, int),
        s=np.array(ss),
        v=v0 * rng.uniform(0.5, 1.0, n),
        v0_base=v0,
        v0=v0.copy(),
        a_max=rng.uniform(1.3, 2.5, n),
        b_comf=rng.uniform(1.5, 2.5, n),
        headway=rng.uniform(1.0, 1.8, n),
        length=size[:, 1].copy(),
        nxt=-np.ones(n, int),
        stop_state=np.zeros(n, int),
        lc_to=-np.ones(n, int),
        lc_t=np.zeros(n),
        lc_dur=np.ones(n),
        ident=np.arange(n),
        group=np.zeros(n, int),
        lat=np.clip(lat_std * rng.standard_normal(n), -WANDER_MAX, WANDER_MAX),
        lat_drive=wander_drive_std(lat_std, lat_tau) * rng.standard_normal(n),
        lat_std=lat_std,
        lat_tau=lat_tau,
    )
    return veh, cats, size


def _pedestrians(
    net: RoadNetwork, centre, radius, n, rng
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pedestrians walking to and fro on walkways and crossings: xy [n, F, 2], yaw, size."""
    paths = [p for p in net.walk_paths if np.linalg.norm(p.mean(0) - centre) < radius]
    if not paths or n == 0:
        return np.zeros((0, FRAMES, 2)), np.zeros((0, FRAMES)), np.zeros((0, 3))
    pick = rng.integers(len(paths), size=n)
    t = np.arange(FRAMES) * 0.5
    xy, yaw = np.zeros((n, FRAMES, 2)), np.zeros((n, FRAMES))
    for i, k in enumerate(pick):
        a, b = paths[k]
        length = np.linalg.norm(b - a)
        u = (b - a) / length
        pos = rng.uniform(0, 2 * length) + rng.uniform(0.9, 1.6) * t
        phase = np.mod(pos, 2 * length)
        along = np.where(phase < length, phase, 2 * length - phase)  # back and forth
        xy[i] = a + along[:, None] * u
        yaw[i] = np.where(phase < length, np.arctan2(u[1], u[0]), np.arctan2(-u[1], -u[0]))
    size = np.column_stack(
        [rng.uniform(0.55, 0.8, n), rng.uniform(0.55, 0.8, n), rng.uniform(1.55, 1.9, n)]
    )
    return xy, yaw, size


def _parked(net: RoadNetwork, centre, radius, n, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parked cars in car-park bays near the centre: xy [n, 2], yaw [n], size."""
    slots = []
    for poly in net.carparks:
        lo, hi = poly.min(0), poly.max(0)
        if np.linalg.norm((lo + hi) / 2 - centre) > radius + 50:
            continue
        for x in np.arange(lo[0] + 2.0, hi[0] - 1.5, 2.8):
            for y in (lo[1] + 3.0, hi[1] - 3.0):
                slots.append((x, y, 0.5 * np.pi if y < (lo[1] + hi[1]) / 2 else -0.5 * np.pi))
    if not slots or n == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3))
    pick = rng.choice(len(slots), size=min(n, len(slots)), replace=False)
    chosen = np.array([slots[i] for i in np.sort(pick)])
    m = len(chosen)
    size = np.column_stack(
        [rng.uniform(1.75, 2.0, m), rng.uniform(4.2, 4.9, m), rng.uniform(1.45, 1.8, m)]
    )
    return chosen[:, :2], chosen[:, 2] + rng.normal(0, 0.05, m), size


@dataclass
class SceneSpec:
    """What to put in one scene; its own generator draws spawn, targets and noise."""

    centre: np.ndarray
    n_vehicles: int
    n_parked: int
    n_pedestrians: int
    radius: float
    target_radius: float
    n_targets: int
    oracle_futures: int
    rng: np.random.Generator


def simulate_scenes(
    g: LaneGraph, net: RoadNetwork, specs: list[SceneSpec], rng: np.random.Generator
) -> list[SceneTracks]:
    """Simulate several scenes of one map together (each its own group of vehicles)."""
    spawned = [_spawn(g, net, sp.centre, sp.radius, sp.n_vehicles, sp.rng) for sp in specs]
    counts = [len(v.lane) for v, _, _ in spawned]
    starts = np.r_[0, np.cumsum(counts)]
    veh = _concat([v for v, _, _ in spawned])
    veh.ident = np.arange(len(veh.lane))
    veh.group = np.repeat(np.arange(len(specs)), counts)

    n_steps = WARMUP_STEPS + STEPS_PER_FRAME * (FRAMES - 1)
    frame_steps = WARMUP_STEPS + STEPS_PER_FRAME * np.arange(FRAMES)
    need_xy = (
        set(frame_steps.tolist())
        | set((frame_steps - 1).tolist())
        | set((frame_steps[:-1] + 1).tolist())
    )
    replay = {
        k: np.zeros((n_steps + 1, len(veh.lane)), getattr(veh, k).dtype)
        for k in ("lane", "s", "v", "lc_to")
    }
    snapshots, xy_at, yaw_at = {}, {}, {}
    snap_steps = set(frame_steps.tolist())
    for t in range(n_steps + 1):
        if t > 0:
            step(g, veh, own_occupancy(g, veh), rng)
        for k in replay:
            replay[k][t] = getattr(veh, k)
        if t in need_xy:
            xy_at[t], yaw_at[t] = positions(g, veh)
        if t in snap_steps:
            snapshots[t] = veh.copy()

    xy = np.stack([xy_at[t] for t in frame_steps], 1)  # [N, F, 2]
    nxt_steps = np.r_[frame_steps[:-1] + 1, frame_steps[-1]]
    motion = np.stack([xy_at[t] for t in nxt_steps], 1) - np.stack(
        [xy_at[t] for t in frame_steps - 1], 1
    )
    lane_yaw = np.stack([yaw_at[t] for t in frame_steps], 1)
    moving = np.linalg.norm(motion, axis=-1) > 0.05
    yaw = np.where(moving, np.arctan2(motion[..., 1], motion[..., 0]), lane_yaw)
    speed = np.stack([snapshots[t].v for t in frame_steps], 1)  # [N, F]

    targets = []
    for i, sp in enumerate(specs):
        lo, hi = starts[i], starts[i + 1]
        targets.append(_pick_targets(xy[lo:hi], speed[lo:hi], sp))
    rows = [
        (i, starts[i] + a, f)
        for i, sp in enumerate(specs)
        if sp.oracle_futures > 0
        for a, f in targets[i]
    ]
    futures = {}
    if rows:
        n_fut = max(sp.oracle_futures for sp in specs)
        fut = oracle_rollouts(g, snapshots, replay, veh, rows, frame_steps, n_fut, len(specs), rng)
        for (i, _, _), f in zip(rows, fut):
            futures.setdefault(i, []).append(f)

    out = []
    for i, sp in enumerate(specs):
        lo, hi = starts[i], starts[i + 1]
        _, cats, size = spawned[i]
        out.append(
            _finish(
                net, sp, cats, size, xy[lo:hi], yaw[lo:hi], speed[lo:hi], targets[i], futures.get(i)
            )
        )
    return out


def _concat(parts: list[Vehicles]) -> Vehicles:
    return Vehicles(
        **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Vehicles)}
    )


def _pick_targets(xy: np.ndarray, speed: np.ndarray, sp: SceneSpec) -> list[tuple[int, int]]:
    """Moving vehicles near the centre with >= 1 s of past and a full 6 s future."""
    near = np.linalg.norm(xy - sp.centre, axis=-1) < sp.target_radius
    ok = (speed > 1.0) & near
    frames = np.arange(PAST_FRAMES, FRAMES - FUTURE_FRAMES)
    cand = [(a, int(f)) for f in frames for a in range(len(xy)) if ok[a, f]]
    if not cand:
        return []
    pick = sp.rng.choice(len(cand), size=min(sp.n_targets, len(cand)), replace=False)
    return sorted((cand[i] for i in pick), key=lambda af: (af[1], af[0]))


def _finish(net, sp, cats, size, veh_xy, veh_yaw, speed, targets, futures) -> SceneTracks:
    rng = sp.rng
    ped_xy, ped_yaw, ped_size = _pedestrians(net, sp.centre, sp.radius, sp.n_pedestrians, rng)
    park_xy, park_yaw, park_size = _parked(net, sp.centre, sp.radius, sp.n_parked, rng)
    n_park = len(park_xy)
    xy = np.concatenate([veh_xy, ped_xy, np.repeat(park_xy[:, None], FRAMES, 1)])
    yaws = np.concatenate([veh_yaw, ped_yaw, np.repeat(park_yaw[:, None], FRAMES, 1)])
    xy = xy + rng.normal(0, POS_NOISE, xy.shape)
    yaws = yaws + rng.normal(0, YAW_NOISE, yaws.shape)
    category = cats + ["human.pedestrian.adult"] * len(ped_xy) + ["vehicle.car"] * n_park
    attribute = (
        ["vehicle.moving"] * len(cats)
        + ["pedestrian.moving"] * len(ped_xy)
        + ["vehicle.parked"] * n_park
    )
    oracle = None
    if futures:
        oracle = np.stack(futures)[:, : sp.oracle_futures]
    return SceneTracks(
        map_name=net.map_name,
        centre=np.asarray(sp.centre, float),
        category=category,
        attribute=attribute,
        size=np.concatenate([size, ped_size, park_size]),
        xy=xy,
        yaw=yaws,
        targets=targets,
        oracle=oracle,
        speed=np.array([speed[a, f] for a, f in targets]),
    )


def oracle_rollouts(
    g, snapshots, replay, veh_all, rows, frame_steps, n_futures, n_groups, rng
) -> np.ndarray:
    """[A, F, 12, 2]: each target (scene, vehicle, frame) re-simulated F times from its state
    at the prediction frame, the other vehicles replayed as recorded."""
    t0 = np.array([frame_steps[f] for _, _, f in rows])
    moments, moment_of_row = np.unique(t0, return_inverse=True)
    starts = [snapshots[t].take(np.array([a])) for (_, a, _), t in zip(rows, t0)]
    veh = _concat(starts)
    veh = veh.take(np.repeat(np.arange(len(rows)), n_futures))
    scene_of_row = np.repeat(np.array([i for i, _, _ in rows]), n_futures)
    veh.group = np.repeat(moment_of_row, n_futures) * n_groups + scene_of_row
    group_of_entry = (np.arange(len(moments))[:, None] * n_groups + veh_all.group[None, :]).ravel()
    ident = np.tile(veh_all.ident, len(moments))
    length = np.tile(veh_all.length, len(moments))
    out = []
    for k in range(STEPS_PER_FRAME * FUTURE_FRAMES):
        at = moments + k
        occ = occupancy(
            len(g.length),
            replay["lane"][at].ravel(),
            replay["s"][at].ravel(),
            replay["v"][at].ravel(),
            length,
            replay["lc_to"][at].ravel(),
            ident,
            group_of_entry,
        )
        step(g, veh, occ, rng)
        if (k + 1) % STEPS_PER_FRAME == 0:
            out.append(positions(g, veh)[0])
    xy = np.stack(out, 1)  # [A*F, 12, 2]
    return xy.reshape(len(rows), n_futures, FUTURE_FRAMES, 2).astype(np.float32)
