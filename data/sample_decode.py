"""Decoding a cached record into a ``SceneSample`` (data.batch).

Node sets: agents, lanes (lane-graph segments), vectors (5-point lane vectors); edges:
lane successor, lane proximal, agent near lane, indexed within the sample. Per-target
tensors (history, gt, pose, candidates) have a leading dimension of 1. Lane poses come from
the map's ``MapTable``, moved into the agent frame here; vectors are labelled per future step
with the one nearest the ground truth.
"""

from __future__ import annotations

import numpy as np
import torch

from data.batch import (
    AGENT_FEATURES,
    CANDIDATE_POINTS,
    CANDIDATES,
    FUTURE_STEPS,
    HISTORY_STEPS,
    LANE_FEATURES,
    VECTOR_FEATURES,
    VECTOR_POINTS,
    SceneSample,
)
from data.config import SampleSettings
from data.features import local_lane_poses
from data.lane_graph import MapTable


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


def record_to_sample(rec: dict, table: MapTable, settings: SampleSettings) -> SceneSample:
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

    def edges(name: str) -> torch.Tensor:
        return t(rec[name].astype(np.int64).reshape(2, -1))

    assert gt.shape[0] == FUTURE_STEPS
    return SceneSample(
        hist=t(rec["hist"].astype(np.float32))[None],
        hist_mask=t(rec["hist_mask"].astype(bool))[None],
        gt=t(gt)[None],
        pose=t(pose.astype(np.float32))[None],
        token=str(rec["token"]),
        map_name=str(rec["map_name"]),
        agents=t(agents),
        agents_mask=t(agents_mask),
        agents_type=t(rec["agents_type"].astype(np.int64)),
        lanes=t(lanes),
        lanes_mask=t(valid),
        lane_is_start=t(rec["lane_is_start"].astype(bool)),
        lane_visit=t(rec["lane_visit"].astype(np.int64)),
        succ_edge_index=edges("succ"),
        prox_edge_index=edges("prox"),
        agent_lane_edge_index=edges("agent_lane"),
        cand=t(cand)[None],
        cand_mask=t(cand_mask)[None],
        cand_label=torch.tensor([int(rec["cand_label"])]),
        cand_agent=t(cand_agent)[None],
        cand_agent_mask=t(cand_agent_mask)[None],
        vec=t(vec),
        vec_label=t(vector_labels(vec, gt)),
    )
