"""Procedural street network of one map location.

A jittered grid of nodes joined by two-way roads of 1-3 lanes per direction.
Removing some interior roads turns 4-way intersections into T intersections and
some nodes into curves (two perpendicular roads) or straight joins where the lane
count changes (forks and merges). Traffic drives on the right. Every node has a
square box; road lanes run between boxes, lane connectors inside them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from data.synthetic.geometry import Piece, pieces_between, sample_pieces

LANE_WIDTH = 3.5
WALKWAY_WIDTH = 3.0
CROSSING_DEPTH = 4.0  # crossings cover the last metres of each incoming lane
STOP_BEFORE_END = 5.0  # vehicles stop this far before the end of a lane with a stop line


@dataclass
class Lane:
    """A road lane or a lane connector: one node of the lane graph."""

    pieces: list[Piece]
    is_connector: bool
    edge: int = -1  # road lanes: road index
    direction: int = 0  # road lanes: 0 a->b, 1 b->a
    index: int = 0  # road lanes: 0 = leftmost (next to the centre line)
    node: int = -1  # connectors: the node they cross
    turn: str = ""  # connectors: straight, left, right
    weight: float = 1.0  # connectors: unnormalised choice weight
    stop_line: bool = False  # road lanes: ends at a stop line
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left: int = -1  # road lanes: neighbour lane to the left (same direction)
    right: int = -1
    poses: np.ndarray | None = None  # [P, 3] sampled centreline

    @property
    def length(self) -> float:
        return sum(p.length for p in self.pieces)


@dataclass
class RoadNetwork:
    map_name: str
    nodes: np.ndarray  # [N, 2] node centres
    node_kind: list[str]  # intersection4, intersection3, curve, join
    node_half: np.ndarray  # [N] half side of the node box
    node_stop: np.ndarray  # [N] bool: stop lines and crossings
    edges: list[tuple[int, int, int]]  # (a, b, lanes per direction)
    lanes: list[Lane]
    road_polygons: list[np.ndarray] = field(default_factory=list)  # one per road (rectangle)
    box_polygons: list[np.ndarray] = field(default_factory=list)  # one per node
    walkways: list[np.ndarray] = field(default_factory=list)
    crossings: list[tuple[np.ndarray, int]] = field(default_factory=list)  # (polygon, node)
    stop_lines: list[tuple[np.ndarray, int]] = field(default_factory=list)
    carparks: list[np.ndarray] = field(default_factory=list)
    walk_paths: list[np.ndarray] = field(default_factory=list)  # [2, 2] segments peds walk on


def _rect(p0: np.ndarray, p1: np.ndarray, half_width: float) -> np.ndarray:
    """Rectangle [4, 2] around the segment p0-p1, counter-clockwise."""
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-u[1], u[0]])
    return np.array(
        [p0 - n * half_width, p1 - n * half_width, p1 + n * half_width, p0 + n * half_width]
    )


def _band(p0: np.ndarray, p1: np.ndarray, off0: float, off1: float) -> np.ndarray:
    """Band [4, 2] along p0-p1 between left offsets off0 < off1."""
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-u[1], u[0]])
    return np.array([p0 + n * off0, p1 + n * off0, p1 + n * off1, p0 + n * off1])


def _grid(rng: np.random.Generator, extent: float, block: tuple[float, float]) -> np.ndarray:
    """Cumulative node coordinates along one axis spanning at least `extent`."""
    xs = [0.0]
    while xs[-1] < extent:
        xs.append(xs[-1] + rng.uniform(*block))
    return np.array(xs)


def _remove_roads(rng, nx, ny, edges, fraction):
    """Drop some interior roads; keep every node at degree >= 2 and the graph connected."""
    order = rng.permutation(len(edges))
    keep = np.ones(len(edges), bool)
    degree = np.zeros(nx * ny, int)
    for a, b in edges:
        degree[a] += 1
        degree[b] += 1
    target = int(fraction * len(edges))
    removed = 0
    for e in order:
        if removed >= target:
            break
        a, b = edges[e]
        if degree[a] <= 2 or degree[b] <= 2:
            continue
        keep[e] = False
        if not _connected(nx * ny, [edges[i] for i in np.flatnonzero(keep)]):
            keep[e] = True
            continue
        degree[a] -= 1
        degree[b] -= 1
        removed += 1
    return [edges[i] for i in np.flatnonzero(keep)]


def _connected(n, edges):
    adj = [[] for _ in range(n)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, stack = {0}, [0]
    while stack:
        for m in adj[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == n


def build_network(
    map_name: str,
    rng: np.random.Generator,
    min_extent: float,
    block: tuple[float, float],
    origin: tuple[float, float],
) -> RoadNetwork:
    gx = _grid(rng, min_extent, block)
    gy = _grid(rng, min_extent, block)
    nx, ny = len(gx), len(gy)
    ids = np.arange(nx * ny).reshape(nx, ny)
    nodes = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2) + np.array(origin)
    edges = [(ids[i, j], ids[i + 1, j]) for i in range(nx - 1) for j in range(ny)]
    edges += [(ids[i, j], ids[i, j + 1]) for i in range(nx) for j in range(ny - 1)]
    edges = _remove_roads(rng, nx, ny, edges, fraction=0.12)
    lanes_per_road = rng.choice([1, 2, 3], size=len(edges), p=[0.3, 0.45, 0.25])
    roads = [(int(a), int(b), int(k)) for (a, b), k in zip(edges, lanes_per_road)]

    incident: list[list[int]] = [[] for _ in range(len(nodes))]
    for e, (a, b, _) in enumerate(roads):
        incident[a].append(e)
        incident[b].append(e)
    node_kind, node_half = [], np.zeros(len(nodes))
    for v, inc in enumerate(incident):
        widest = max(roads[e][2] for e in inc) * LANE_WIDTH
        if len(inc) >= 3:
            node_kind.append(f"intersection{len(inc)}")
            node_half[v] = widest + 5.0
        else:
            dirs = [_direction_from(nodes, roads[e], v) for e in inc]
            straight = abs(float(dirs[0] @ dirs[1]) + 1.0) < 1e-6
            node_kind.append("join" if straight else "curve")
            node_half[v] = widest + (12.0 if straight else 14.0)
    is_junction = np.array([k.startswith("intersection") for k in node_kind])
    node_stop = is_junction & (rng.random(len(nodes)) < 0.45)

    net = RoadNetwork(map_name, nodes, node_kind, node_half, node_stop, roads, lanes=[])
    _add_road_lanes(net)
    _add_connectors(net, incident, rng)
    _add_areas(net, rng)
    for lane in net.lanes:
        lane.poses = sample_pieces(lane.pieces)
    return net


def _direction_from(nodes, road, v):
    a, b, _ = road
    other = b if a == v else a
    d = nodes[other] - nodes[v]
    return d / np.linalg.norm(d)


def _add_road_lanes(net: RoadNetwork) -> None:
    for e, (a, b, k) in enumerate(net.edges):
        for direction, (s, t) in enumerate([(a, b), (b, a)]):
            u = (net.nodes[t] - net.nodes[s]) / np.linalg.norm(net.nodes[t] - net.nodes[s])
            n = np.array([-u[1], u[0]])
            yaw = math.atan2(u[1], u[0])
            length = (
                float(np.linalg.norm(net.nodes[t] - net.nodes[s]))
                - net.node_half[s]
                - net.node_half[t]
            )
            ids = []
            for i in range(k):
                p0 = net.nodes[s] + u * net.node_half[s] - n * (i + 0.5) * LANE_WIDTH
                lane = Lane(
                    [Piece("S", float(p0[0]), float(p0[1]), yaw, length)], False, e, direction, i
                )
                lane.stop_line = bool(net.node_stop[t])
                ids.append(len(net.lanes))
                net.lanes.append(lane)
            for i, lid in enumerate(ids):
                net.lanes[lid].left = ids[i - 1] if i > 0 else -1
                net.lanes[lid].right = ids[i + 1] if i + 1 < k else -1


def _road_lanes(net, e, direction):
    return sorted(
        (
            i
            for i, ln in enumerate(net.lanes)
            if not ln.is_connector and ln.edge == e and ln.direction == direction
        ),
        key=lambda i: net.lanes[i].index,
    )


# Base choice weights by (turn, lane position): history (the lane) hints at the route.
_WEIGHTS = {
    "single": {"left": 0.3, "straight": 0.4, "right": 0.3},
    "leftmost": {"left": 0.55, "straight": 0.45, "right": 0.1},
    "middle": {"left": 0.25, "straight": 0.5, "right": 0.25},
    "rightmost": {"left": 0.1, "straight": 0.45, "right": 0.55},
}


def _add_connectors(net: RoadNetwork, incident: list[list[int]], rng: np.random.Generator) -> None:
    lanes_of = {}
    for e in range(len(net.edges)):
        for d in (0, 1):
            lanes_of[e, d] = _road_lanes(net, e, d)
    for v, inc in enumerate(incident):
        node_bias = {t: rng.uniform(0.6, 1.4) for t in ("left", "straight", "right")}
        for e_in in inc:
            a, b, _ = net.edges[e_in]
            d_in = 0 if b == v else 1  # lanes arriving at v
            in_dir = -_direction_from(net.nodes, net.edges[e_in], v)
            incoming = lanes_of[e_in, d_in]
            exits = {}
            for e_out in inc:
                if e_out == e_in:
                    continue
                out_dir = _direction_from(net.nodes, net.edges[e_out], v)
                cross = in_dir[0] * out_dir[1] - in_dir[1] * out_dir[0]
                turn = "straight" if abs(cross) < 0.5 else ("left" if cross > 0 else "right")
                a2, b2, _ = net.edges[e_out]
                exits[turn] = lanes_of[e_out, 0 if a2 == v else 1]
            n_in = len(incoming)
            for k, lane_in in enumerate(incoming):
                # Left turns from the left half of the road, right turns from the right half
                # (a middle lane may do both), straight from every lane.
                allowed = {"straight"}
                if 2 * k <= n_in - 1:
                    allowed.add("left")
                if 2 * k >= n_in - 1:
                    allowed.add("right")
                usable = [t for t in exits if t in allowed] or list(exits)
                pos = (
                    "single"
                    if n_in == 1
                    else ("leftmost" if k == 0 else ("rightmost" if k == n_in - 1 else "middle"))
                )
                for turn in usable:
                    out = exits[turn]
                    targets = _target_lanes(turn, k, n_in, len(out))
                    for j in targets:
                        w = _WEIGHTS[pos][turn] * node_bias[turn] / len(targets)
                        _connect(net, lane_in, out[j], v, turn, w)


def _target_lanes(turn: str, k: int, n_in: int, n_out: int) -> list[int]:
    if turn == "left":
        return [min(k, n_out - 1)]
    if turn == "right":
        return [n_out - 1 - min(n_in - 1 - k, n_out - 1)]
    targets = [min(k, n_out - 1)]
    if k == n_in - 1 and n_out > n_in:  # fork: the kerb lane feeds the extra lanes
        targets += list(range(n_in, n_out))
    return targets


def _connect(net, lane_in, lane_out, node, turn, weight):
    start = net.lanes[lane_in].pieces[-1].end()
    end_piece = net.lanes[lane_out].pieces[0]
    pieces = pieces_between(start, (end_piece.x, end_piece.y, end_piece.yaw))
    c = Lane(pieces, True, node=node, turn=turn, weight=weight)
    cid = len(net.lanes)
    net.lanes.append(c)
    c.successors.append(lane_out)
    c.predecessors.append(lane_in)
    net.lanes[lane_in].successors.append(cid)
    net.lanes[lane_out].predecessors.append(cid)


def _add_areas(net: RoadNetwork, rng: np.random.Generator) -> None:
    """Road and box polygons, walkways, crossings, stop lines and car parks."""
    for v, c in enumerate(net.nodes):
        h = net.node_half[v]
        net.box_polygons.append(c + np.array([[-h, -h], [h, -h], [h, h], [-h, h]]))
    for a, b, k in net.edges:
        u = (net.nodes[b] - net.nodes[a]) / np.linalg.norm(net.nodes[b] - net.nodes[a])
        p0 = net.nodes[a] + u * net.node_half[a]
        p1 = net.nodes[b] - u * net.node_half[b]
        half = k * LANE_WIDTH
        net.road_polygons.append(_rect(p0, p1, half))
        for side in (1.0, -1.0):
            band = _band(p0, p1, side * (half + 0.3), side * (half + 0.3 + WALKWAY_WIDTH))
            net.walkways.append(band)
            off = side * (half + 0.3 + WALKWAY_WIDTH / 2)
            n = np.array([-u[1], u[0]])
            net.walk_paths.append(np.array([p0 + n * off, p1 + n * off]))
        for end, node, sign in ((p1, b, 1.0), (p0, a, -1.0)):
            if not net.node_stop[node]:
                continue
            inner = end - sign * u * CROSSING_DEPTH
            net.crossings.append((_rect(inner, end, half), node))
            net.walk_paths.append(
                np.array(
                    [
                        (inner + end) / 2 + np.array([-u[1], u[0]]) * half,
                        (inner + end) / 2 - np.array([-u[1], u[0]]) * half,
                    ]
                )
            )
            # Stop line across the lanes that arrive at this node (right of the centre line).
            s0 = end - sign * u * STOP_BEFORE_END
            s1 = end - sign * u * (STOP_BEFORE_END - 0.5)
            n = np.array([-u[1], u[0]]) * sign
            net.stop_lines.append((np.array([s0, s1, s1 - n * half, s0 - n * half]), node))
    _add_carparks(net, rng)


def _add_carparks(net: RoadNetwork, rng: np.random.Generator, share: float = 0.15) -> None:
    """Car parks inside some grid cells, clear of the roads and walkways around them."""
    xs = np.unique(np.round(net.nodes[:, 0], 3))
    ys = np.unique(np.round(net.nodes[:, 1], 3))
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            if rng.random() > share:
                continue
            margin = 3 * LANE_WIDTH + WALKWAY_WIDTH + 8.0
            x0, x1 = xs[i] + margin, xs[i + 1] - margin
            y0, y1 = ys[j] + margin, ys[j + 1] - margin
            if x1 - x0 < 20 or y1 - y0 < 20:
                continue
            w, h = min(x1 - x0, 40.0), min(y1 - y0, 30.0)
            cx, cy = rng.uniform(x0 + w / 2, x1 - w / 2), rng.uniform(y0 + h / 2, y1 - h / 2)
            net.carparks.append(
                np.array(
                    [
                        [cx - w / 2, cy - h / 2],
                        [cx + w / 2, cy - h / 2],
                        [cx + w / 2, cy + h / 2],
                        [cx - w / 2, cy + h / 2],
                    ]
                )
            )
