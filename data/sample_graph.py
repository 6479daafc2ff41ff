"""Decoding a cached record into a torch-geometric ``HeteroData`` sample.

Node types ``agent``, ``lane`` (lane-graph segments), ``vector`` (5-point lane vectors); edge
types ``(lane, successor, lane)``, ``(lane, proximal, lane)``, ``(agent, near, lane)``.
Per-target tensors (history, gt, pose, candidates) are graph-level attributes with a leading
dimension of 1. Lane poses come from the map's ``MapTable``, moved into the agent frame here;
vectors are labelled per future step with the one nearest the ground truth.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch
from torch_geometric.data import HeteroData

from data.batch import (
    AGENT_FEATURES,
    CANDIDATE_POINTS,
    CANDIDATES,
    FUTURE_STEPS,
    HISTORY_STEPS,
    LANE_FEATURES,
    VECTOR_FEATURES,
    VECTOR_POINTS,
)
from data.config import SampleSettings
from data.features import local_lane_poses
from data.lane_graph import MapTable

SUCCESSOR = ("lane", "successor", "lane")
PROXIMAL = ("lane", "proximal", "lane")
AGENT_LANE = ("agent", "near", "lane")


def lane_vectors(lanes: np.ndarray, valid: np.ndarray, turn: np.ndarray, inter: np.ndarray):
    """Cut segments into VECTOR_POINTS-pose vectors: [Nv, VECTOR_POINTS, VECTOR_FEATURES].

    A vector keeps the poses of one chunk; poses outside the crop repeat the
    nearest valid pose of the chunk, and chunks without a valid pose are dropped.
    ``turn`` is per segment (+1 left, -1 right), ``inter`` per segment.
    """
    n, P = valid.shape
    chunks = -(-P // VECTOR_POINTS)
    pad = chunks * VECTOR_POINTS - P
    idx = np.arange(chunks * VECTOR_POINTS).reshape(chunks, VECTOR_POINTS)
    ok = np.pad(valid, ((0, 0), (0, pad)))[:, idx]  # [n, chunks, V]
    pos = np.broadcast_to(idx, ok.shape)
    # forward-fill then back-fill the index of a valid pose within each chunk
    ffill = np.maximum.accumulate(np.where(ok, pos, -1), axis=-1)
    big = chunks * VECTOR_POINTS
    bfill = np.flip(np.minimum.accumulate(np.flip(np.where(ok, pos, big), -1), axis=-1), -1)
    src = np.where(ffill >= 0, ffill, bfill)
    keep = ok.any(-1)  # [n, chunks]
    seg = np.broadcast_to(np.arange(n)[:, None, None], ok.shape)
    src = np.minimum(src, P - 1)
    pts = lanes[seg[keep], src[keep]]  # [Nv, V, F_LANE]
    seg_of = seg[keep][:, 0]
    vec = np.zeros((len(pts), VECTOR_POINTS, VECTOR_FEATURES), np.float32)
    vec[..., 0:2] = pts[..., 0:2]
    vec[..., 2] = (turn[seg_of] > 0)[:, None]
    vec[..., 3] = (turn[seg_of] < 0)[:, None]
    vec[..., 4] = inter[seg_of][:, None]
    vec[..., 5] = pts[..., 2]
    return vec


def vector_labels(vec: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """[Nv, T] bool: True at step t for the vector with the pose nearest gt[t]."""
    label = np.zeros((len(vec), len(gt)), dtype=bool)
    if len(vec):
        diff = vec[None, :, :, :2] - gt[:, None, None]
        d = np.einsum("tvpc,tvpc->tvp", diff, diff).min(-1)  # squared, [T, Nv]
        label[d.argmin(1), np.arange(len(gt))] = True
    return label


def _precache(store) -> None:
    # PyG creates this dict lazily and, until then, looks it up through a raised
    # AttributeError on every attribute set: creating it first makes building a
    # sample several times faster.
    store.__dict__.setdefault("_cached_attr", defaultdict(set))


def record_to_hetero(rec: dict, table: MapTable, settings: SampleSettings) -> HeteroData:
    pose = rec["pose"].astype(np.float64)
    ids = rec["lane_ids"].astype(np.int64)
    xy, yaw, valid = local_lane_poses(table, ids, pose, settings.extent)
    lanes = np.zeros((len(ids), xy.shape[1], LANE_FEATURES), np.float32)
    lanes[..., 0:2] = xy
    lanes[..., 2] = yaw
    lanes[..., 3:5] = table.seg_flags[ids]
    lanes[~valid] = 0.0
    lane_of = table.seg_lane[ids]
    vec = lane_vectors(lanes, valid, table.lane_turn[lane_of], table.lane_intersection[lane_of])
    gt = rec["gt"].astype(np.float32)

    agents = rec["agents"].astype(np.float32)
    agents_mask = rec["agents_mask"].astype(bool)
    nc = len(rec["cand"])
    cand = np.zeros((CANDIDATES, CANDIDATE_POINTS, 2), np.float32)
    cand[:nc] = rec["cand"]
    cand_mask = np.arange(CANDIDATES) < nc
    cand_agent = np.zeros((CANDIDATES, HISTORY_STEPS, AGENT_FEATURES), np.float32)
    cand_agent_mask = np.zeros((CANDIDATES, HISTORY_STEPS), bool)
    which = rec["cand_agent"].astype(np.int64)
    has = which >= 0
    cand_agent[:nc][has] = agents[which[has]]
    cand_agent_mask[:nc][has] = agents_mask[which[has]]

    t = torch.from_numpy
    data = HeteroData()
    for store in (data._global_store, data["agent"], data["lane"], data["vector"]):
        _precache(store)
    for key in (SUCCESSOR, PROXIMAL, AGENT_LANE):
        _precache(data[key])
    data["agent"].x = t(agents)
    data["agent"].mask = t(agents_mask)
    data["agent"].type = t(rec["agents_type"].astype(np.int64))
    data["agent"].num_nodes = len(agents)
    data["lane"].x = t(lanes)
    data["lane"].mask = t(valid)
    data["lane"].is_start = t(rec["lane_is_start"].astype(bool))
    data["lane"].visit = t(rec["lane_visit"].astype(np.int64))
    data["lane"].num_nodes = len(ids)
    data["vector"].x = t(vec)
    data["vector"].label = t(vector_labels(vec, gt))
    data["vector"].num_nodes = len(vec)
    data[SUCCESSOR].edge_index = t(rec["succ"].astype(np.int64).reshape(2, -1))
    data[PROXIMAL].edge_index = t(rec["prox"].astype(np.int64).reshape(2, -1))
    data[AGENT_LANE].edge_index = t(rec["agent_lane"].astype(np.int64).reshape(2, -1))
    data.hist = t(rec["hist"].astype(np.float32))[None]
    data.hist_mask = t(rec["hist_mask"].astype(bool))[None]
    data.gt = t(gt)[None]
    data.pose = t(pose.astype(np.float32))[None]
    data.cand = t(cand)[None]
    data.cand_mask = t(cand_mask)[None]
    data.cand_label = torch.tensor([int(rec["cand_label"])])
    data.cand_agent = t(cand_agent)[None]
    data.cand_agent_mask = t(cand_agent_mask)[None]
    data.token = rec["token"]
    data.map_name = rec["map_name"]
    assert data.gt.shape[1] == FUTURE_STEPS
    return data
