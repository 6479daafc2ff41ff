"""Building one prediction sample from the devkit: the compact record stored in the cache.

A record holds what depends on the target (history, future, surrounding agents, the lane
segment ids of its crop and how it relates to them, its lane candidates) in its agent frame,
cropped to ``SampleSettings.extent``; the lane geometry stays in the map's ``MapTable``.
"""

from __future__ import annotations

import numpy as np

from common.errors import SampleError
from data.batch import (
    AGENT_FEATURES,
    AGENT_TYPE_PEDESTRIAN,
    AGENT_TYPE_VEHICLE,
    CANDIDATE_POINTS,
    CANDIDATES,
    FUTURE_STEPS,
    HISTORY_STEPS,
)
from data.config import SampleSettings
from data.frames import global_to_local, local_to_global
from data.lane_graph import MapTable, wrap_angle

STEP_SECONDS = 0.5


def quaternion_yaw(rotation) -> float:
    """Yaw of a [w, x, y, z] quaternion: the devkit's quaternion_yaw, without pyquaternion."""
    w, x, y, z = rotation
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def in_extent(xy: np.ndarray, extent) -> np.ndarray:
    xmin, xmax, ymin, ymax = extent
    return (xy[..., 0] >= xmin) & (xy[..., 0] <= xmax) & (xy[..., 1] >= ymin) & (xy[..., 1] <= ymax)


def agent_type(category: str) -> int | None:
    if category.startswith("vehicle."):
        return AGENT_TYPE_VEHICLE
    if category.startswith("human.pedestrian."):
        return AGENT_TYPE_PEDESTRIAN
    return None


class DevkitReader:
    """The devkit half of building a sample: what PredictHelper says about one target.

    Runs in the process that holds the (large) ``NuScenes`` tables; its output, a
    small dict of arrays in the agent frame, goes to the workers that do the map
    geometry (``SampleBuilder``), so the workers never need the tables.
    """

    def __init__(self, nusc, helper, settings: SampleSettings):
        self.nusc = nusc
        self.helper = helper
        self.s = settings

    def _timestamp(self, record) -> float:
        return 1e-6 * self.nusc.get("sample", record["sample_token"])["timestamp"]

    def _history(self, instance: str, sample: str, pose: np.ndarray):
        """[H, F] features and [H] mask, oldest first; missing steps are 0 and False."""
        now = self.helper.get_sample_annotation(instance, sample)
        past = self.helper.get_past_for_agent(instance, sample, 2.0, False, just_xy=False)
        t_now = self._timestamp(now)
        H = HISTORY_STEPS
        rows: list[tuple | None] = [None] * H  # (x, y, yaw, t) per step
        for r in (now, *past):  # most recent first
            tr = self._timestamp(r)
            row = H - 1 - int(round((t_now - tr) / STEP_SECONDS))
            if 0 <= row < H and rows[row] is None:
                x, y = r["translation"][:2]
                rows[row] = (x, y, quaternion_yaw(r["rotation"]), tr)
        mask = np.array([r is not None for r in rows])
        xy = np.array([(r[0], r[1]) if r else (0.0, 0.0) for r in rows])
        feats = np.zeros((H, AGENT_FEATURES), dtype=np.float32)
        feats[:, :2] = global_to_local(xy, pose)
        # Speed, acceleration and yaw rate from consecutive annotations, like the devkit's
        # velocity / acceleration / heading_change_rate (NaN there -> 0 and no mask here).
        speed = [None] * H
        for i in range(1, H):
            a, b = rows[i - 1], rows[i]
            if a is None or b is None:
                continue
            dt = b[3] - a[3]
            speed[i] = float(np.hypot(b[0] - a[0], b[1] - a[1])) / dt
            feats[i, 2] = speed[i]
            feats[i, 4] = float(wrap_angle(b[2] - a[2])) / dt
            if speed[i - 1] is not None:
                feats[i, 3] = (speed[i] - speed[i - 1]) / dt
        feats[~mask] = 0.0
        return feats, mask

    def read(self, token: str, require_future: bool = True) -> dict:
        """Target, future and surrounding agents of ``token``; raises SampleError.

        Without ``require_future`` a target whose future is not (fully) annotated gets a
        stationary placeholder future: forecasting never reads it, only training labels do."""
        try:
            instance, sample = token.split("_")
        except ValueError:
            raise SampleError(token, "token is not '<instance>_<sample>'") from None
        try:
            ann = self.helper.get_sample_annotation(instance, sample)
        except KeyError:
            raise SampleError(token, "no sample_annotation for this instance and sample") from None
        pose = np.array([*ann["translation"][:2], quaternion_yaw(ann["rotation"])], float)
        future = self.helper.get_future_for_agent(instance, sample, 6.0, in_agent_frame=False)
        if len(future) >= FUTURE_STEPS:
            gt_global = np.asarray(future[:FUTURE_STEPS], float)
        elif not require_future:
            gt_global = np.repeat(pose[None, :2], FUTURE_STEPS, axis=0)
        else:
            raise SampleError(token, f"the future has {len(future)} of {FUTURE_STEPS} steps")
        hist, hist_mask = self._history(instance, sample, pose)
        agents, agents_mask, agents_type, agents_now = self._agents(instance, sample, pose)
        return {
            "token": token,
            "map_name": self.helper.get_map_name_from_sample_token(sample),
            "pose": pose,
            "gt_global": gt_global,
            "gt": global_to_local(gt_global, pose),
            "hist": hist,
            "hist_mask": hist_mask,
            "agents": agents,
            "agents_mask": agents_mask,
            "agents_type": agents_type,
            "agents_now": agents_now,
        }

    def _agents(self, instance: str, sample: str, pose: np.ndarray):
        anns = [
            (ann, kind)
            for ann in self.helper.get_annotations_for_sample(sample)
            if ann["instance_token"] != instance
            and (kind := agent_type(ann["category_name"])) is not None
        ]
        H = HISTORY_STEPS
        pos = global_to_local(
            np.asarray([a["translation"][:2] for a, _ in anns], float).reshape(-1, 2), pose
        )
        inside = np.nonzero(in_extent(pos, self.s.extent))[0]
        if len(inside) == 0:
            return (
                np.zeros((0, H, AGENT_FEATURES), np.float32),
                np.zeros((0, H), bool),
                np.zeros(0, np.int8),
                np.zeros((0, 2)),
            )
        hist = [self._history(anns[i][0]["instance_token"], sample, pose) for i in inside]
        return (
            np.stack([h[0] for h in hist]),
            np.stack([h[1] for h in hist]),
            np.asarray([anns[i][1] for i in inside]),
            pos[inside],
        )


class SampleBuilder:
    """The map half: lane graph crop, start nodes, visits, candidates (no devkit tables)."""

    def __init__(self, maps: dict[str, MapTable], settings: SampleSettings):
        self.maps = maps
        self.s = settings

    def build(self, raw: dict) -> dict:
        """The cache record of a ``DevkitReader.read`` result; raises SampleError."""
        token, map_name = raw["token"], raw["map_name"]
        if map_name not in self.maps:
            raise SampleError(token, f"map {map_name!r} was not loaded")
        table = self.maps[map_name]
        pose = raw["pose"]
        gt, agents_now = raw["gt"], raw["agents_now"]

        ids, lane_xy, lane_yaw, lane_valid = self._lanes(table, pose)
        if len(ids) == 0:
            raise SampleError(token, f"no lane or lane connector of map {map_name} in the extent")
        lane_is_start = self._start_nodes(lane_xy, lane_yaw, lane_valid)
        lane_visit = self._visits(gt, lane_xy, lane_yaw, lane_valid)
        agent_lane = self._agent_lane_edges(agents_now, lane_xy, lane_valid)
        cand = self._candidates(table, ids[lane_is_start], pose)
        cand_label = self._closest_candidate(cand, gt)
        cand_agent = self._candidate_agents(cand, agents_now)

        return {
            "token": token,
            "map_name": map_name,
            "pose": raw["pose"],
            "gt_global": raw["gt_global"],
            "hist": raw["hist"],
            "hist_mask": raw["hist_mask"],
            "gt": gt.astype(np.float32),
            "agents": raw["agents"].astype(np.float16),
            "agents_mask": raw["agents_mask"],
            "agents_type": raw["agents_type"].astype(np.int8),
            "lane_ids": ids.astype(np.int32),
            "lane_is_start": lane_is_start,
            "lane_visit": lane_visit.astype(np.int16),
            "succ": table.induced_edges("successor", ids).astype(np.int16),
            "prox": table.induced_edges("proximal", ids).astype(np.int16),
            "agent_lane": agent_lane.astype(np.int16),
            "cand": cand.astype(np.float16),
            "cand_label": np.int8(cand_label),
            "cand_agent": cand_agent.astype(np.int16),
        }

    def _lanes(self, table: MapTable, pose: np.ndarray):
        """Segments with a pose in the extent, their local poses, relative yaws and validity."""
        xmin, xmax, ymin, ymax = self.s.extent
        centre = local_to_global(np.array([(xmin + xmax) / 2, (ymin + ymax) / 2]), pose)
        radius = 0.5 * float(np.hypot(xmax - xmin, ymax - ymin))
        ids = table.segments_near(centre, radius)
        xy, yaw, valid = local_lane_poses(table, ids, pose, self.s.extent)
        keep = valid.any(axis=1)
        return ids[keep], xy[keep], yaw[keep], valid[keep]

    def _start_nodes(self, xy, yaw, valid) -> np.ndarray:
        dist = np.where(valid, np.linalg.norm(xy, axis=-1), np.inf)
        aligned = np.abs(wrap_angle(yaw)) <= self.s.start_yaw
        start = ((dist <= self.s.start_radius) & aligned).any(axis=1)
        if not start.any():  # off the lanes: start from the nearest segment
            start[np.argmin(dist.min(axis=1))] = True
        return start

    def _visits(self, gt, xy, yaw, valid) -> np.ndarray:
        """Order in which the future visits each node (-1: never)."""
        n, P = valid.shape
        diff = xy[None] - gt[:, None, None]  # [T, n, P, 2]
        dist = np.sqrt(np.einsum("tnpc,tnpc->tnp", diff, diff))
        dist[:, ~valid] = np.inf
        motion = np.diff(np.concatenate([np.zeros((1, 2)), gt]), axis=0)  # [T, 2]
        moving = np.linalg.norm(motion, axis=1) > 0.5
        heading = np.arctan2(motion[:, 1], motion[:, 0]) - np.pi / 2
        # while moving, prefer lanes heading the same way as the motion
        misaligned = np.abs(wrap_angle(yaw[None] - heading[:, None, None])) > np.pi / 4
        dist = dist + np.where(misaligned & moving[:, None, None], 2 * self.s.visit_radius, 0.0)
        flat = dist.reshape(len(gt), -1)
        best = flat.argmin(axis=1)
        near = flat[np.arange(len(gt)), best] <= self.s.visit_radius
        visit = np.full(n, -1, dtype=np.int64)
        order = 0
        for node in (best[near] // P).tolist():
            if visit[node] < 0:
                visit[node] = order
                order += 1
        return visit

    def _agent_lane_edges(self, agents_now, xy, valid) -> np.ndarray:
        if len(agents_now) == 0:
            return np.zeros((2, 0), np.int64)
        d = np.linalg.norm(agents_now[:, None, None] - xy[None], axis=-1)
        near = (np.where(valid[None], d, np.inf) <= self.s.agent_lane_radius).any(axis=-1)
        return np.stack(np.nonzero(near))

    def _candidates(self, table: MapTable, starts: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Up to CANDIDATES lane sequences through the start nodes, [C, P, 2] local."""
        s_fwd, s_back = self.s.cand_forward, self.s.cand_backward
        origin = pose[:2]
        lens = table.seg_len.astype(float) * self.s.lane_resolution
        starts = sorted(
            starts.tolist(),
            key=lambda sg: np.linalg.norm(
                table.seg_xy[sg, : table.seg_len[sg]] - origin, axis=1
            ).min(),
        )
        out: list[np.ndarray] = []
        for start in starts:
            back = []
            length, seg = 0.0, start
            while length < s_back + lens[start]:
                preds = table.predecessors(seg)
                if len(preds) == 0 or int(preds[0]) in back or int(preds[0]) == start:
                    break
                seg = int(preds[0])
                back.append(seg)
                length += lens[seg]
            for path in _forward_paths(table, start, s_fwd + lens[start], lens):
                segs = back[::-1] + path
                pts = np.concatenate([table.seg_xy[sg, : table.seg_len[sg]] for sg in segs])
                line = _resample(pts, origin, s_back, s_fwd, CANDIDATE_POINTS)
                local = global_to_local(line, pose)
                if any(np.abs(local - c).max() < self.s.cand_dedup for c in out):
                    continue
                out.append(local)
                if len(out) == CANDIDATES:
                    return np.stack(out)
        return np.stack(out) if out else np.zeros((0, CANDIDATE_POINTS, 2))

    @staticmethod
    def _closest_candidate(cand: np.ndarray, gt: np.ndarray) -> int:
        if len(cand) == 0:
            return 0
        d = np.linalg.norm(cand[:, None] - gt[None, :, None], axis=-1).min(-1)  # [C, T]
        return int(np.argmin(d.mean(axis=1)))

    def _candidate_agents(self, cand: np.ndarray, agents_now: np.ndarray) -> np.ndarray:
        """Per candidate, the agent nearest ahead of the target along it (-1: none)."""
        out = np.full(len(cand), -1, dtype=np.int64)
        if len(cand) == 0 or len(agents_now) == 0:
            return out
        d = np.linalg.norm(cand[:, None] - agents_now[None, :, None], axis=-1)  # [C, Na, P]
        nearest = d.argmin(-1)
        arc = -self.s.cand_backward + (self.s.cand_forward + self.s.cand_backward) * nearest / (
            CANDIDATE_POINTS - 1
        )
        along = (d.min(-1) <= self.s.cand_agent_radius) & (arc > 0)
        arc = np.where(along, arc, np.inf)
        best = arc.argmin(-1)
        has = np.isfinite(arc.min(-1))
        out[has] = best[has]
        return out


def local_lane_poses(table: MapTable, ids: np.ndarray, pose: np.ndarray, extent):
    """Segment poses in the agent frame of ``pose``: xy [n, P, 2], relative yaw [n, P],
    valid [n, P]."""
    P = table.seg_xy.shape[1]
    xy = global_to_local(table.seg_xy[ids], pose)
    yaw = wrap_angle(table.seg_yaw[ids].astype(np.float64) - float(pose[2]))
    valid = (np.arange(P)[None] < table.seg_len[ids][:, None]) & in_extent(xy, extent)
    return xy, yaw, valid


def _forward_paths(table: MapTable, start: int, reach: float, lens: np.ndarray, limit: int = 64):
    """Segment paths from ``start`` along successors until ``reach`` metres (or a dead end)."""
    paths = []
    stack = [([start], lens[start])]
    while stack and len(paths) < limit:
        path, length = stack.pop()
        nxt = [int(s) for s in table.successors(path[-1]) if int(s) not in path]
        if length >= reach or not nxt:
            paths.append(path)
            continue
        for s in reversed(nxt):
            stack.append((path + [s], length + lens[s]))
    return paths


def _resample(pts: np.ndarray, origin: np.ndarray, back: float, fwd: float, n: int) -> np.ndarray:
    """``n`` points from ``back`` m behind to ``fwd`` m ahead of the projection of ``origin``."""
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-6])
    pts = pts[keep]
    if len(pts) == 1:
        return np.repeat(pts, n, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s0 = arc[int(np.argmin(np.linalg.norm(pts - origin, axis=1)))]
    s = s0 + np.linspace(-back, fwd, n)
    return np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], axis=-1)
