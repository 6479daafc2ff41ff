"""The road network as flat numpy arrays for the vectorised traffic simulator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.synthetic.roads import RoadNetwork

LATERAL_ACCEL = 2.0  # m/s^2 drivers accept in curves: v_max = sqrt(a * R)


@dataclass
class LaneGraph:
    length: np.ndarray  # [M]
    is_connector: np.ndarray  # [M] bool
    succ: np.ndarray  # [M, K] successor lane ids, -1 padding
    succ_cum: np.ndarray  # [M, K] cumulative choice probabilities (2.0 on padding)
    left: np.ndarray  # [M] neighbour lane (same direction) or -1
    right: np.ndarray  # [M]
    stop: np.ndarray  # [M] bool: a stop line at the lane's end
    has_choice: np.ndarray  # [M] bool: more than one successor
    v_curve: np.ndarray  # [M] curve speed limit (inf when straight)
    pts: np.ndarray  # [P, 2] all centreline points
    seg_yaw: np.ndarray  # [P] heading of the segment starting at each point
    gcum: np.ndarray  # [P] arc length, shifted per lane so it increases globally
    base: np.ndarray  # [M] gcum value of each lane's first point
    off: np.ndarray  # [M] index of each lane's first point
    npts: np.ndarray  # [M]

    def pose(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline xy [n, 2] and heading [n] at distance s along each lane."""
        s = np.clip(s, 0.0, self.length[lane])
        i = np.searchsorted(self.gcum, self.base[lane] + s, side="right") - 1
        i = np.clip(i, self.off[lane], self.off[lane] + self.npts[lane] - 2)
        seg = self.gcum[i + 1] - self.gcum[i]
        f = ((self.base[lane] + s - self.gcum[i]) / np.maximum(seg, 1e-9))[:, None]
        xy = self.pts[i] * (1 - f) + self.pts[i + 1] * f
        return xy, self.seg_yaw[i]


def build_lane_graph(net: RoadNetwork) -> LaneGraph:
    m = len(net.lanes)
    k = max(len(ln.successors) for ln in net.lanes)
    succ = -np.ones((m, k), int)
    succ_cum = np.full((m, k), 2.0)
    v_curve = np.full(m, np.inf)
    for i, ln in enumerate(net.lanes):
        ids = ln.successors
        succ[i, : len(ids)] = ids
        w = np.array([net.lanes[j].weight for j in ids])
        succ_cum[i, : len(ids)] = np.cumsum(w / w.sum())
        succ_cum[i, len(ids) - 1] = 1.0
        arcs = [p.radius for p in ln.pieces if p.kind != "S"]
        if arcs and ln.is_connector:
            v_curve[i] = np.sqrt(LATERAL_ACCEL * min(arcs))
    pts, yaw, gcum, base, off, npts, length = [], [], [], [], [], [], []
    start, count = 0.0, 0
    for ln in net.lanes:
        p = ln.poses[:, :2]
        d = np.linalg.norm(np.diff(p, axis=0), axis=1)
        cum = np.r_[0.0, np.cumsum(d)]
        seg = np.arctan2(np.diff(p[:, 1]), np.diff(p[:, 0]))
        pts.append(p)
        yaw.append(np.r_[seg, seg[-1]])
        gcum.append(start + cum)
        base.append(start)
        off.append(count)
        npts.append(len(p))
        length.append(cum[-1])
        start += cum[-1] + 1.0
        count += len(p)
    return LaneGraph(
        length=np.array(length),
        is_connector=np.array([ln.is_connector for ln in net.lanes]),
        succ=succ,
        succ_cum=succ_cum,
        left=np.array([ln.left for ln in net.lanes]),
        right=np.array([ln.right for ln in net.lanes]),
        stop=np.array([ln.stop_line for ln in net.lanes]),
        has_choice=np.array([len(ln.successors) > 1 for ln in net.lanes]),
        v_curve=v_curve,
        pts=np.concatenate(pts),
        seg_yaw=np.concatenate(yaw),
        gcum=np.concatenate(gcum),
        base=np.array(base),
        off=np.array(off),
        npts=np.array(npts),
    )
