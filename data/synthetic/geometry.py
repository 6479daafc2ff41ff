"""Centreline pieces (straight lines and circular arcs) and their sampling.

A lane is a list of pieces; each piece becomes one devkit arcline path, so the
polyline the simulator drives on is exactly what ``discretize_lanes`` returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STRAIGHT_RADIUS = 999.999  # the devkit's radius for straight arcline paths


@dataclass(frozen=True)
class Piece:
    kind: str  # "S" straight, "L" left arc, "R" right arc
    x: float
    y: float
    yaw: float  # start pose, yaw from the global x axis
    length: float
    radius: float = STRAIGHT_RADIUS

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """Poses [len(t), 3] at arc lengths t along the piece."""
        t = np.asarray(t, dtype=float)
        if self.kind == "S":
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            return np.stack([self.x + c * t, self.y + s * t, np.full_like(t, self.yaw)], -1)
        sign = 1.0 if self.kind == "L" else -1.0
        cx = self.x - sign * self.radius * math.sin(self.yaw)
        cy = self.y + sign * self.radius * math.cos(self.yaw)
        yaw = self.yaw + sign * t / self.radius
        x = cx + sign * self.radius * np.sin(yaw)
        y = cy - sign * self.radius * np.cos(yaw)
        return np.stack([x, y, yaw], -1)

    def end(self) -> tuple[float, float, float]:
        x, y, yaw = self.pose_at(np.array([self.length]))[0]
        return float(x), float(y), float(yaw)

    def arcline(self) -> dict:
        """The devkit's arcline_path_3 record for this piece."""
        ex, ey, eyaw = self.end()
        shape = {"S": "LSR", "L": "LSL", "R": "RSR"}[self.kind]
        lengths = [0.0, self.length, 0.0] if self.kind == "S" else [self.length, 0.0, 0.0]
        return {
            "start_pose": [round(self.x, 4), round(self.y, 4), round(_wrap(self.yaw), 6)],
            "end_pose": [round(ex, 4), round(ey, 4), round(_wrap(eyaw), 6)],
            "shape": shape,
            "radius": round(self.radius, 4),
            "segment_length": [round(v, 4) for v in lengths],
        }


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def pieces_between(p0: tuple[float, float, float], p1: tuple[float, float, float]) -> list[Piece]:
    """Pieces from pose p0 to pose p1: a line, an S-bend (lateral shift) or a 90-degree turn."""
    x0, y0, a0 = p0
    x1, y1, a1 = p1
    u = np.array([math.cos(a0), math.sin(a0)])
    n = np.array([-u[1], u[0]])
    d = np.array([x1 - x0, y1 - y0])
    turn = _wrap(a1 - a0)
    if abs(turn) < 1e-3:
        fwd, lat = float(d @ u), float(d @ n)
        if abs(lat) < 1e-3:
            return [Piece("S", x0, y0, a0, fwd)]
        phi = 2 * math.atan(abs(lat) / fwd)
        radius = fwd / (2 * math.sin(phi))
        first, second = ("L", "R") if lat > 0 else ("R", "L")
        a = Piece(first, x0, y0, a0, radius * phi, radius)
        ax, ay, ayaw = a.end()
        return [a, Piece(second, ax, ay, ayaw, radius * phi, radius)]
    # Turn: corner where the two lane lines meet; arc of the largest radius that fits.
    u1 = np.array([math.cos(a1), math.sin(a1)])
    mat = np.column_stack([u, -u1])
    t0, t1 = np.linalg.solve(mat, np.array([x1, y1]) - np.array([x0, y0]))
    d0, d1 = float(t0), float(-t1)
    radius = min(d0, d1)
    kind = "L" if turn > 0 else "R"
    pieces = []
    if d0 - radius > 1e-3:
        pieces.append(Piece("S", x0, y0, a0, d0 - radius))
    sx, sy, syaw = pieces[-1].end() if pieces else (x0, y0, a0)
    arc = Piece(kind, sx, sy, syaw, radius * abs(turn), radius)
    pieces.append(arc)
    if d1 - radius > 1e-3:
        ex, ey, eyaw = arc.end()
        pieces.append(Piece("S", ex, ey, eyaw, d1 - radius))
    return pieces


def sample_pieces(pieces: list[Piece], step: float = 0.5) -> np.ndarray:
    """Poses [P, 3] every ~step metres along the whole lane, both ends included."""
    out = []
    for i, p in enumerate(pieces):
        k = max(int(math.ceil(p.length / step)), 1)
        t = np.linspace(0.0, p.length, k + 1)
        out.append(p.pose_at(t if i == 0 else t[1:]))
    return np.concatenate(out)


def offset_polyline(poses: np.ndarray, offset: float) -> np.ndarray:
    """Points [P, 2] shifted `offset` metres to the left of the poses' headings."""
    n = np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], -1)
    return poses[:, :2] + offset * n
