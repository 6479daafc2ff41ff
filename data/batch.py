"""The typed batch every member model consumes, and the sample it is stacked from.

``SceneSample`` is one target's sample (``data.sample_decode.record_to_sample``), ``SceneBatch`` a
batch of them (``SceneBatch.collate``).

Everything is in the target's agent frame (origin at the target's current
position, heading along +y), metres and seconds. Sizes:

- B samples (targets), H = 5 history steps (oldest first, index -1 = now),
  T = 12 future steps, F_AGENT = 5 agent features (x, y, speed, accel,
  yaw_rate), F_LANE = 5 lane-pose features (x, y, yaw, on_stop_line,
  on_ped_crossing).
- Flattened node sets carry a ``*_batch`` vector mapping each row to its
  sample in [0, B).
- Lane and vector yaws are headings relative to the target's heading (0 along
  +y, positive to the left, in (-pi, pi]); flags are 0/1 floats; masked rows
  and padded poses are 0. ``pose`` is float32 (targets files keep float64).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch

HISTORY_STEPS = 5
FUTURE_STEPS = 12
AGENT_FEATURES = 5  # x, y, speed, acceleration, yaw rate
LANE_FEATURES = 5  # x, y, yaw, on_stop_line, on_ped_crossing
LANE_SEGMENT_POSES = 20
CANDIDATES = 15
CANDIDATE_POINTS = 50
VECTOR_POINTS = 5
VECTOR_FEATURES = 6  # x, y, turn_left, turn_right, in_intersection, yaw

AGENT_TYPE_VEHICLE = 0
AGENT_TYPE_PEDESTRIAN = 1


@dataclass(frozen=True)
class SceneSample:
    """One target's sample: SceneBatch's fields for B = 1, without the ``*_batch`` vectors,
    edge indices local to the sample. Samples are memoised and shared (data.dataset), so
    they are read-only: a flip (data.augment) makes a new one."""

    hist: torch.Tensor  # [1, H, F_AGENT]
    hist_mask: torch.Tensor  # [1, H]
    gt: torch.Tensor  # [1, T, 2]
    pose: torch.Tensor  # [1, 3]
    token: str
    map_name: str
    agents: torch.Tensor  # [na, H, F_AGENT]
    agents_mask: torch.Tensor  # [na, H]
    agents_type: torch.Tensor  # [na]
    lanes: torch.Tensor  # [nl, LANE_SEGMENT_POSES, F_LANE]
    lanes_mask: torch.Tensor  # [nl, LANE_SEGMENT_POSES]
    lane_is_start: torch.Tensor  # [nl]
    lane_visit: torch.Tensor  # [nl]
    succ_edge_index: torch.Tensor  # [2, es], lane ids in [0, nl)
    prox_edge_index: torch.Tensor  # [2, ep], lane ids in [0, nl)
    agent_lane_edge_index: torch.Tensor  # [2, eal], row 0 agent id in [0, na), row 1 lane id
    cand: torch.Tensor  # [1, CANDIDATES, CANDIDATE_POINTS, 2]
    cand_mask: torch.Tensor  # [1, CANDIDATES]
    cand_label: torch.Tensor  # [1]
    cand_agent: torch.Tensor  # [1, CANDIDATES, H, F_AGENT]
    cand_agent_mask: torch.Tensor  # [1, CANDIDATES, H]
    vec: torch.Tensor  # [nv, VECTOR_POINTS, VECTOR_FEATURES]
    vec_label: torch.Tensor  # [nv, T]


# SceneBatch fields stacked row-wise from the samples' fields of the same name.
STACKED = (
    *("hist", "hist_mask", "gt", "pose"),
    *("cand", "cand_mask", "cand_label", "cand_agent", "cand_agent_mask"),
    *("agents", "agents_mask", "agents_type"),
    *("lanes", "lanes_mask", "lane_is_start", "lane_visit"),
    *("vec", "vec_label"),
)


@dataclass
class SceneBatch:
    # -- the target, one row per sample --------------------------------------
    hist: torch.Tensor  # [B, H, F_AGENT] float
    hist_mask: torch.Tensor  # [B, H] bool, False where the devkit had no past
    gt: torch.Tensor  # [B, T, 2] float, ground-truth future (agent frame)
    pose: torch.Tensor  # [B, 3] float, global (x, y, yaw) of the agent frame
    tokens: list[str]  # [B] "<instance>_<sample>"
    map_names: list[str]  # [B]

    # -- surrounding agents (vehicles and pedestrians), flattened ------------
    agents: torch.Tensor  # [Na, H, F_AGENT]
    agents_mask: torch.Tensor  # [Na, H] bool
    agents_type: torch.Tensor  # [Na] long, AGENT_TYPE_*
    agents_batch: torch.Tensor  # [Na] long in [0, B)

    # -- lane graph (PGP-style), flattened lane-segment nodes ----------------
    lanes: torch.Tensor  # [Nl, LANE_SEGMENT_POSES, F_LANE]
    lanes_mask: torch.Tensor  # [Nl, LANE_SEGMENT_POSES] bool (segments are <= 20 poses)
    lanes_batch: torch.Tensor  # [Nl] long in [0, B)
    lane_is_start: torch.Tensor  # [Nl] bool, nodes the target may start on
    lane_visit: torch.Tensor  # [Nl] long, order in which the GT future visits it, -1 if never
    succ_edge_index: torch.Tensor  # [2, Es] long, lane -> lane (global node ids)
    prox_edge_index: torch.Tensor  # [2, Ep] long, lane -> lane
    agent_lane_edge_index: torch.Tensor  # [2, Eal] long, row 0: agent id in [0, Na), row 1: lane id

    # -- lane candidates (LaPred-style), dense ------------------------------
    cand: torch.Tensor  # [B, CANDIDATES, CANDIDATE_POINTS, 2]
    cand_mask: torch.Tensor  # [B, CANDIDATES] bool, padded candidates are False
    cand_label: torch.Tensor  # [B] long, index of the candidate closest to gt
    cand_agent: torch.Tensor  # [B, CANDIDATES, H, F_AGENT], nearest agent along each candidate
    cand_agent_mask: torch.Tensor  # [B, CANDIDATES, H] bool (all False: no agent)

    # -- short lane vectors (LAformer-style), flattened ---------------------
    vec: torch.Tensor  # [Nv, VECTOR_POINTS, VECTOR_FEATURES]
    vec_batch: torch.Tensor  # [Nv] long in [0, B)
    vec_label: torch.Tensor  # [Nv, T] bool: True at step t for the vector nearest gt[t]

    @property
    def size(self) -> int:
        return self.hist.shape[0]

    def to(self, device: torch.device | str) -> SceneBatch:
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            moved[f.name] = value.to(device) if torch.is_tensor(value) else value
        return SceneBatch(**moved)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if torch.is_tensor(getattr(self, f.name))
        }

    @classmethod
    def collate(cls, samples: Sequence[SceneSample]) -> SceneBatch:
        """Stack samples field by field: node rows are concatenated in sample order, each
        ``*_batch`` vector names a row's sample, and edge indices are shifted by the rows of
        the earlier samples, so they index the batch's ``agents`` / ``lanes``."""
        stacked = {name: torch.cat([getattr(s, name) for s in samples]) for name in STACKED}

        def rows(name: str) -> torch.Tensor:
            return torch.tensor([getattr(s, name).shape[0] for s in samples])

        def owner(counts: torch.Tensor) -> torch.Tensor:
            return torch.repeat_interleave(torch.arange(len(samples)), counts)

        def edges(name: str, src_start: torch.Tensor, dst_start: torch.Tensor) -> torch.Tensor:
            local = [getattr(s, name) for s in samples]
            shift = torch.stack([src_start, dst_start])  # [2, B]: each sample's first rows
            per_edge = torch.tensor([e.shape[1] for e in local])
            return torch.cat(local, dim=1) + torch.repeat_interleave(shift, per_edge, dim=1)

        lanes, agents = rows("lanes"), rows("agents")
        lane_start, agent_start = lanes.cumsum(0) - lanes, agents.cumsum(0) - agents
        return cls(
            **stacked,
            tokens=[s.token for s in samples],
            map_names=[s.map_name for s in samples],
            agents_batch=owner(agents),
            lanes_batch=owner(lanes),
            vec_batch=owner(rows("vec")),
            succ_edge_index=edges("succ_edge_index", lane_start, lane_start),
            prox_edge_index=edges("prox_edge_index", lane_start, lane_start),
            agent_lane_edge_index=edges("agent_lane_edge_index", agent_start, lane_start),
        )
