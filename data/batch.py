"""The typed batch every member model consumes (``SceneBatch.from_hetero`` of a PyG batch).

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
    def from_hetero(cls, batch) -> SceneBatch:
        """The typed view of a PyG ``Batch`` of samples made by ``data.sample_graph.record_to_hetero``.

        PyG has already offset each ``edge_index`` by the node counts of earlier samples,
        so the edge indices here are global row ids of ``agents`` / ``lanes``.
        """
        agent, lane, vector = batch["agent"], batch["lane"], batch["vector"]

        def edges(key: tuple[str, str, str]) -> torch.Tensor:
            return (
                batch[key].edge_index
                if "edge_index" in batch[key]
                else torch.zeros(2, 0, dtype=torch.long)
            )

        def as_list(value) -> list[str]:
            return [value] if isinstance(value, str) else list(value)

        return cls(
            hist=batch.hist,
            hist_mask=batch.hist_mask,
            gt=batch.gt,
            pose=batch.pose,
            tokens=as_list(batch.token),
            map_names=as_list(batch.map_name),
            agents=agent.x,
            agents_mask=agent.mask,
            agents_type=agent.type,
            agents_batch=agent.batch,
            lanes=lane.x,
            lanes_mask=lane.mask,
            lanes_batch=lane.batch,
            lane_is_start=lane.is_start,
            lane_visit=lane.visit,
            succ_edge_index=edges(("lane", "successor", "lane")),
            prox_edge_index=edges(("lane", "proximal", "lane")),
            agent_lane_edge_index=edges(("agent", "near", "lane")),
            cand=batch.cand,
            cand_mask=batch.cand_mask,
            cand_label=batch.cand_label,
            cand_agent=batch.cand_agent,
            cand_agent_mask=batch.cand_agent_mask,
            vec=vector.x,
            vec_batch=vector.batch,
            vec_label=vector.label,
        )
