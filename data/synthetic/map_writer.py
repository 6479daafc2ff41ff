"""RoadNetwork -> the devkit's map expansion JSON (version 1.3 layout)."""

from __future__ import annotations

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union

from data.synthetic.geometry import offset_polyline
from data.synthetic.presets import CANVAS
from data.synthetic.roads import LANE_WIDTH, RoadNetwork
from data.synthetic.tokens import TokenMaker

LIST_LAYERS = (
    "polygon",
    "line",
    "node",
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
    "lane_connector",
)


def empty_map(map_name: str) -> dict:
    """A valid map with no records (for locations a world does not use)."""
    out = {"version": "1.3", "canvas_edge": list(CANVAS[map_name])}
    out.update({layer: [] for layer in LIST_LAYERS})
    out["arcline_path_3"] = {}
    out["connectivity"] = {}
    return out


class _MapBuilder:
    def __init__(self, map_name: str, seed: int) -> None:
        self.tok = TokenMaker(seed, map_name)
        self.m = empty_map(map_name)
        self._count = 0

    def _next(self, kind: str) -> str:
        self._count += 1
        return self.tok(kind, self._count)

    def nodes(self, pts: np.ndarray) -> list[str]:
        tokens = []
        for x, y in np.round(np.asarray(pts, float), 3).tolist():
            t = self._next("node")
            self.m["node"].append({"token": t, "x": x, "y": y})
            tokens.append(t)
        return tokens

    def polygon(self, exterior: np.ndarray, holes: list[np.ndarray] = ()) -> str:
        t = self._next("polygon")
        self.m["polygon"].append(
            {
                "token": t,
                "exterior_node_tokens": self.nodes(exterior),
                "holes": [{"node_tokens": self.nodes(h)} for h in holes],
            }
        )
        return t

    def line(self, pts: np.ndarray) -> str:
        t = self._next("line")
        self.m["line"].append({"token": t, "node_tokens": self.nodes(pts)})
        return t

    def record(self, layer: str, **fields) -> str:
        t = self._next(layer)
        self.m[layer].append({"token": t, **fields})
        return t


def _ring(poly: Polygon) -> list[np.ndarray]:
    ext = np.asarray(poly.exterior.coords)[:-1]
    holes = [np.asarray(h.coords)[:-1] for h in poly.interiors]
    return [ext, *holes]


def _lane_outline(poses: np.ndarray) -> np.ndarray:
    """Lane polygon: left edge forward, right edge back; 1 point per ~2 m is plenty."""
    keep = np.unique(np.r_[np.arange(0, len(poses), 4), len(poses) - 1])
    p = poses[keep]
    left = offset_polyline(p, LANE_WIDTH / 2)
    right = offset_polyline(p, -LANE_WIDTH / 2)
    return np.concatenate([right, left[::-1]])


def build_map_json(net: RoadNetwork, seed: int) -> tuple[dict, list[str]]:
    """Map JSON and the token of each lane of net.lanes (same order)."""
    b = _MapBuilder(net.map_name, seed)
    m = b.m

    # Drivable area: one record whose polygons are the union of roads, boxes and car parks.
    shapes = [Polygon(p) for p in net.road_polygons + net.box_polygons + net.carparks]
    union = unary_union(shapes)
    parts = list(union.geoms) if union.geom_type == "MultiPolygon" else [union]
    da_polys = []
    for part in parts:
        ext, *holes = _ring(part)
        da_polys.append(b.polygon(ext, holes))
    da = b.record("drivable_area", polygon_tokens=da_polys)

    road_seg = []
    for (a, bb, _), poly in zip(net.edges, net.road_polygons):
        road_seg.append(
            b.record(
                "road_segment",
                polygon_token=b.polygon(poly),
                is_intersection=False,
                drivable_area_token=da,
            )
        )
        mid = net.nodes[[a, bb]]
        b.record("road_divider", line_token=b.line(mid), road_segment_token=road_seg[-1])
    box_seg = []
    for v, poly in enumerate(net.box_polygons):
        inter = net.node_kind[v].startswith("intersection")
        box_seg.append(
            b.record(
                "road_segment",
                polygon_token=b.polygon(poly),
                is_intersection=inter,
                drivable_area_token=da,
            )
        )

    lane_tokens = [b.tok("lane", i) for i in range(len(net.lanes))]
    for i, lane in enumerate(net.lanes):
        token = lane_tokens[i]
        poly = b.polygon(_lane_outline(lane.poses))
        if lane.is_connector:
            m["lane_connector"].append({"token": token, "polygon_token": poly})
        else:
            p = lane.poses
            n0 = np.array([-np.sin(p[0, 2]), np.cos(p[0, 2])]) * LANE_WIDTH / 2
            n1 = np.array([-np.sin(p[-1, 2]), np.cos(p[-1, 2])]) * LANE_WIDTH / 2
            m["lane"].append(
                {
                    "token": token,
                    "polygon_token": poly,
                    "lane_type": "CAR",
                    "from_edge_line_token": b.line(np.array([p[0, :2] - n0, p[0, :2] + n0])),
                    "to_edge_line_token": b.line(np.array([p[-1, :2] - n1, p[-1, :2] + n1])),
                    "left_lane_divider_segments": [],
                    "right_lane_divider_segments": [],
                }
            )
        m["arcline_path_3"][token] = [piece.arcline() for piece in lane.pieces]
        m["connectivity"][token] = {
            "incoming": [lane_tokens[j] for j in lane.predecessors],
            "outgoing": [lane_tokens[j] for j in lane.successors],
        }

    for e in range(len(net.edges)):
        for direction in (0, 1):
            ids = [
                i
                for i, ln in enumerate(net.lanes)
                if not ln.is_connector and ln.edge == e and ln.direction == direction
            ]
            p = net.lanes[ids[0]].poses
            q = net.lanes[ids[-1]].poses
            outline = np.concatenate(
                [
                    offset_polyline(q[[0, -1]], -LANE_WIDTH / 2),
                    offset_polyline(p[[-1, 0]], LANE_WIDTH / 2),
                ]
            )
            b.record(
                "road_block",
                polygon_token=b.polygon(outline),
                from_edge_line_token="",
                to_edge_line_token="",
                road_segment_token=road_seg[e],
            )

    crossing_tokens: dict[int, list[str]] = {}
    for poly, node in net.crossings:
        t = b.record(
            "ped_crossing", polygon_token=b.polygon(poly), road_segment_token=box_seg[node]
        )
        crossing_tokens.setdefault(node, []).append(t)
    for poly, node in net.stop_lines:
        b.record(
            "stop_line",
            polygon_token=b.polygon(poly),
            stop_line_type="STOP_SIGN",
            ped_crossing_tokens=crossing_tokens.get(node, []),
            traffic_light_tokens=[],
            road_block_token="",
        )
    for poly in net.walkways:
        b.record("walkway", polygon_token=b.polygon(poly))
    for poly in net.carparks:
        b.record(
            "carpark_area", polygon_token=b.polygon(poly), orientation=0.0, road_block_token=""
        )
    return m, lane_tokens
