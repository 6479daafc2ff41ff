"""``MapTable``: the lane graph of one map (segments of at most ``segment_poses`` poses with
``successor`` and ``proximal`` edges, global coordinates), built once per cache key from the
devkit's discretised lanes and shared by every sample on that map (data/README.md)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import shapely
from scipy.spatial import cKDTree

from common.errors import DataError

TURN_THRESHOLD = np.pi / 6  # heading change over a lane that makes it a turn


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class MapTable:
    """Segment arrays of one map (S segments of at most P poses, L lanes)."""

    name: str
    seg_xy: np.ndarray  # [S, P, 2] float64, global
    seg_yaw: np.ndarray  # [S, P] float32, global heading
    seg_flags: np.ndarray  # [S, P, 2] bool: on_stop_line, on_ped_crossing
    seg_len: np.ndarray  # [S] int16, number of valid poses
    seg_lane: np.ndarray  # [S] int32, lane index
    lane_tokens: np.ndarray  # [L] str
    lane_turn: np.ndarray  # [L] int8: +1 left turn, -1 right turn, 0 straight
    lane_intersection: np.ndarray  # [L] bool (lane connectors, intersection road segments)
    succ: np.ndarray  # [2, Es] int32 segment -> segment
    prox: np.ndarray  # [2, Ep] int32, symmetric

    def __post_init__(self) -> None:
        valid = np.arange(self.seg_xy.shape[1])[None] < self.seg_len[:, None]
        self.pose_seg = np.nonzero(valid)[0].astype(np.int32)
        self.pose_xy = self.seg_xy[valid]
        self.tree = cKDTree(self.pose_xy) if len(self.pose_xy) else None
        n = len(self.seg_len)
        self.succ_ptr, self.succ_dst = _csr(self.succ[0], self.succ[1], n)
        self.pred_ptr, self.pred_dst = _csr(self.succ[1], self.succ[0], n)
        self.prox_ptr, self.prox_dst = _csr(self.prox[0], self.prox[1], n)

    @property
    def num_segments(self) -> int:
        return len(self.seg_len)

    def successors(self, seg: int) -> np.ndarray:
        return self.succ_dst[self.succ_ptr[seg] : self.succ_ptr[seg + 1]]

    def predecessors(self, seg: int) -> np.ndarray:
        return self.pred_dst[self.pred_ptr[seg] : self.pred_ptr[seg + 1]]

    def segments_near(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted ids of segments with a pose within ``radius`` of ``xy``."""
        if self.tree is None:
            return np.zeros(0, dtype=np.int32)
        idx = self.tree.query_ball_point(xy, radius)
        return np.unique(self.pose_seg[np.asarray(idx, dtype=np.int64)])

    def induced_edges(self, kind: str, ids: np.ndarray) -> np.ndarray:
        """Edges of ``kind`` (successor or proximal) among the sorted segment ``ids``, as
        local indices into ``ids``: [2, E]."""
        ptr, dst = (
            (self.succ_ptr, self.succ_dst)
            if kind == "successor"
            else (self.prox_ptr, self.prox_dst)
        )
        n = len(ids)
        counts = ptr[ids + 1] - ptr[ids]
        total = int(counts.sum())
        if total == 0:
            return np.zeros((2, 0), dtype=np.int64)
        src = np.repeat(np.arange(n), counts)
        starts = np.repeat(ptr[ids] - (np.cumsum(counts) - counts), counts)
        targets = dst[starts + np.arange(total)]
        pos = np.searchsorted(ids, targets)
        pos_c = np.minimum(pos, n - 1)
        ok = (pos < n) & (ids[pos_c] == targets)
        return np.stack([src[ok], pos_c[ok]])

    def save(self, path: Path) -> None:
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "name"}
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, name=np.array(self.name), **arrays)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> MapTable:
        with np.load(path, allow_pickle=False) as z:
            return cls.from_arrays(z)

    @classmethod
    def from_arrays(cls, arrays) -> MapTable:
        """The table of the arrays ``save`` wrote (a mapping of name -> array)."""
        kw = {f.name: arrays[f.name] for f in fields(cls) if f.name != "name"}
        return cls(name=str(arrays["name"]), **kw)


def _csr(src: np.ndarray, dst: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(src, kind="stable")
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(ptr, src + 1, 1)
    return np.cumsum(ptr), dst[order].astype(np.int32)


def _polygon_union(nusc_map, layer: str):
    polys = [nusc_map.extract_polygon(r["polygon_token"]) for r in getattr(nusc_map, layer)]
    polys = [p for p in polys if p.is_valid and not p.is_empty]
    if not polys:
        return None
    union = shapely.union_all(polys)
    shapely.prepare(union)
    return union


def _inside(union, xy: np.ndarray) -> np.ndarray:
    if union is None or len(xy) == 0:
        return np.zeros(len(xy), dtype=bool)
    return shapely.contains_xy(union, xy[:, 0], xy[:, 1])


def _discretise(nusc_map, token: str, resolution: float) -> np.ndarray:
    from nuscenes.map_expansion.arcline_path_utils import discretize_lane

    poses = np.asarray(discretize_lane(nusc_map.arcline_path_3.get(token, []), resolution), float)
    if len(poses) == 0:
        return np.zeros((0, 3))
    # Consecutive arcline paths share their end/start pose: drop the duplicates.
    step = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-3])
    return poses[keep]


def build_map_table(
    nusc_map,
    resolution: float = 1.0,
    segment_poses: int = 20,
    proximal_radius: float = 4.0,
    proximal_yaw: float = np.pi / 4,
) -> MapTable:
    """Discretise every lane and connector of ``nusc_map`` and build both edge sets."""
    records = [(r["token"], False) for r in nusc_map.lane] + [
        (r["token"], True) for r in nusc_map.lane_connector
    ]
    intersections = [
        nusc_map.extract_polygon(r["polygon_token"])
        for r in nusc_map.road_segment
        if r.get("is_intersection")
    ]
    inter_union = shapely.union_all(intersections) if intersections else None
    if inter_union is not None:
        shapely.prepare(inter_union)

    lane_tokens, lane_turn, lane_inter = [], [], []
    seg_xy, seg_yaw, seg_len, seg_lane = [], [], [], []
    first_seg, last_seg = {}, {}
    for token, is_connector in records:
        poses = _discretise(nusc_map, token, resolution)
        if len(poses) < 2:
            continue
        lane = len(lane_tokens)
        lane_tokens.append(token)
        turn = float(wrap_angle(poses[-1, 2] - poses[0, 2]))
        lane_turn.append(1 if turn > TURN_THRESHOLD else -1 if turn < -TURN_THRESHOLD else 0)
        mid = poses[len(poses) // 2, :2][None]
        lane_inter.append(bool(is_connector or _inside(inter_union, mid)[0]))
        first_seg[token] = len(seg_len)
        for start in range(0, len(poses), segment_poses):
            chunk = poses[start : start + segment_poses]
            xy = np.zeros((segment_poses, 2))
            yaw = np.zeros(segment_poses)
            xy[: len(chunk)] = chunk[:, :2]
            yaw[: len(chunk)] = chunk[:, 2]
            seg_xy.append(xy)
            seg_yaw.append(yaw)
            seg_len.append(len(chunk))
            seg_lane.append(lane)
        last_seg[token] = len(seg_len) - 1

    n = len(seg_len)
    if n == 0:
        empty = np.zeros((2, 0), dtype=np.int32)
        return MapTable(
            name=nusc_map.map_name,
            seg_xy=np.zeros((0, segment_poses, 2)),
            seg_yaw=np.zeros((0, segment_poses), np.float32),
            seg_flags=np.zeros((0, segment_poses, 2), bool),
            seg_len=np.zeros(0, np.int16),
            seg_lane=np.zeros(0, np.int32),
            lane_tokens=np.zeros(0, dtype="<U1"),
            lane_turn=np.zeros(0, np.int8),
            lane_intersection=np.zeros(0, bool),
            succ=empty,
            prox=empty,
        )
    seg_xy_a = np.stack(seg_xy)
    seg_len_a = np.asarray(seg_len, np.int16)
    seg_lane_a = np.asarray(seg_lane, np.int32)
    valid = np.arange(segment_poses)[None] < seg_len_a[:, None]

    flags = np.zeros((n, segment_poses, 2), bool)
    pts = seg_xy_a[valid]
    flags[..., 0][valid] = _inside(_polygon_union(nusc_map, "stop_line"), pts)
    flags[..., 1][valid] = _inside(_polygon_union(nusc_map, "ped_crossing"), pts)

    # Successors: the next segment of the same lane, then lane -> outgoing lanes.
    succ = [(s, s + 1) for s in range(n - 1) if seg_lane_a[s] == seg_lane_a[s + 1]]
    for token in lane_tokens:
        try:
            outgoing = nusc_map.get_outgoing_lane_ids(token)
        except ValueError as exc:
            raise DataError(
                f"map {nusc_map.map_name}: lane {token} has no 'connectivity' entry in "
                f"{nusc_map.json_fname}; the map expansion file is incomplete"
            ) from exc
        succ += [(last_seg[token], first_seg[o]) for o in outgoing if o in first_seg]
    succ_a = np.asarray(sorted(set(succ)), dtype=np.int32).reshape(-1, 2).T

    # Proximal: any two poses within the radius, not successors, similar mean heading.
    pose_seg = np.nonzero(valid)[0]
    pairs = cKDTree(pts).query_pairs(proximal_radius, output_type="ndarray")
    sp = pose_seg[pairs]
    sp = sp[sp[:, 0] != sp[:, 1]]
    sp = np.unique(np.sort(sp, axis=1), axis=0)
    yaw_a = np.stack(seg_yaw)
    mean_yaw = np.arctan2(
        (np.sin(yaw_a) * valid).sum(1), (np.cos(yaw_a) * valid).sum(1)
    )  # circular mean
    if len(sp):
        aligned = np.abs(wrap_angle(mean_yaw[sp[:, 0]] - mean_yaw[sp[:, 1]])) <= proximal_yaw
        sp = sp[aligned]
        succ_keys = set(map(tuple, succ_a.T.tolist())) if succ_a.size else set()
        not_succ = [(a, b) not in succ_keys and (b, a) not in succ_keys for a, b in sp.tolist()]
        sp = sp[np.asarray(not_succ, dtype=bool)] if len(sp) else sp
    prox = np.concatenate([sp, sp[:, ::-1]], axis=0) if len(sp) else np.zeros((0, 2), int)
    prox = prox[np.lexsort((prox[:, 1], prox[:, 0]))] if len(prox) else prox

    return MapTable(
        name=nusc_map.map_name,
        seg_xy=seg_xy_a,
        seg_yaw=yaw_a.astype(np.float32),
        seg_flags=flags,
        seg_len=seg_len_a,
        seg_lane=seg_lane_a,
        lane_tokens=np.asarray(lane_tokens),
        lane_turn=np.asarray(lane_turn, np.int8),
        lane_intersection=np.asarray(lane_inter, bool),
        succ=succ_a,
        prox=prox.T.astype(np.int32).reshape(2, -1),
    )
