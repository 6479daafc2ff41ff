"""The typed batch every member model consumes.

The datamodule stores one sample as a torch-geometric ``HeteroData`` and
batches with PyG's loader; ``SceneBatch.from_hetero`` turns that batch into
this flat, typed view so that models never depend on PyG's storage details
(only the PGP-style member uses the edge indices, with PyG layers).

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
        """The typed view of a PyG ``Batch`` of samples made by ``data.scene.record_to_hetero``.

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


def random_batch(batch_size: int = 4, seed: int = 0) -> SceneBatch:
    """A shape-correct batch of random numbers, for model unit tests.

    Every sample has at least one lane, one start lane, one candidate and one
    lane vector, so every model path is exercised. Real samples come from
    the datamodule; this exists so models can be tested without a world.
    """
    g = torch.Generator().manual_seed(seed)
    B, H, T = batch_size, HISTORY_STEPS, FUTURE_STEPS

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    def counts(low: int, high: int) -> torch.Tensor:
        return torch.randint(low, high + 1, (B,), generator=g)

    def batch_vector(per_sample: torch.Tensor) -> torch.Tensor:
        return torch.repeat_interleave(torch.arange(B), per_sample)

    # Target walks forward along +y at a random speed.
    speed = 2.0 + 10.0 * torch.rand(B, generator=g)
    t_hist = torch.arange(-H + 1, 1, dtype=torch.float32) * 0.5
    t_fut = torch.arange(1, T + 1, dtype=torch.float32) * 0.5
    hist = torch.zeros(B, H, AGENT_FEATURES)
    hist[:, :, 1] = speed[:, None] * t_hist[None]
    hist[:, :, 2] = speed[:, None]
    hist[:, :, 0] = 0.05 * rand(B, H)
    hist_mask = torch.ones(B, H, dtype=torch.bool)
    hist_mask[0, :2] = False  # one target with a short past
    gt = torch.stack([0.3 * t_fut[None].expand(B, T) * rand(B, 1), speed[:, None] * t_fut], dim=-1)

    na = counts(0, 4)
    agents_batch = batch_vector(na)
    Na = int(na.sum())
    agents = rand(Na, H, AGENT_FEATURES) * 10
    agents_mask = torch.rand(Na, H, generator=g) > 0.2
    agents_type = torch.randint(0, 2, (Na,), generator=g)

    nl = counts(2, 6)
    lanes_batch = batch_vector(nl)
    Nl = int(nl.sum())
    lanes = rand(Nl, LANE_SEGMENT_POSES, LANE_FEATURES) * 10
    lanes_mask = torch.ones(Nl, LANE_SEGMENT_POSES, dtype=torch.bool)
    lanes_mask[:, 15:] = torch.rand(Nl, 1, generator=g) > 0.5
    offsets = torch.cumsum(nl, 0) - nl
    lane_is_start = torch.zeros(Nl, dtype=torch.bool)
    lane_is_start[offsets] = True
    lane_visit = torch.full((Nl,), -1, dtype=torch.long)
    succ, prox = [], []
    for b in range(B):
        first, n = int(offsets[b]), int(nl[b])
        for i in range(n - 1):  # a chain, visited in order by the GT
            succ.append((first + i, first + i + 1))
        if n >= 3:
            prox.append((first, first + 2))
        lane_visit[first : first + min(n, 3)] = torch.arange(min(n, 3))
    succ_edge_index = torch.tensor(succ, dtype=torch.long).T.reshape(2, -1)
    prox_edge_index = torch.tensor(prox, dtype=torch.long).T.reshape(2, -1)
    al = [(a, int(offsets[agents_batch[a]])) for a in range(Na)]
    agent_lane_edge_index = torch.tensor(al, dtype=torch.long).T.reshape(2, -1)

    C, P = CANDIDATES, CANDIDATE_POINTS
    cand = rand(B, C, P, 2) * 5
    cand[..., 1] += torch.linspace(-20, 80, P)
    nc = counts(1, C)
    cand_mask = torch.arange(C)[None] < nc[:, None]
    cand_label = (torch.rand(B, generator=g) * nc).long()
    cand_agent = rand(B, C, H, AGENT_FEATURES)
    cand_agent_mask = torch.rand(B, C, H, generator=g) > 0.5

    nv = counts(1, 8)
    vec_batch = batch_vector(nv)
    Nv = int(nv.sum())
    vec = rand(Nv, VECTOR_POINTS, VECTOR_FEATURES)
    vec_label = torch.zeros(Nv, T, dtype=torch.bool)
    voffsets = torch.cumsum(nv, 0) - nv
    for b in range(B):
        pick = torch.randint(0, int(nv[b]), (T,), generator=g) + voffsets[b]
        vec_label[pick, torch.arange(T)] = True

    return SceneBatch(
        hist=hist,
        hist_mask=hist_mask,
        gt=gt,
        pose=rand(B, 3),
        tokens=[f"inst{b}_samp{b}" for b in range(B)],
        map_names=["boston-seaport"] * B,
        agents=agents,
        agents_mask=agents_mask,
        agents_type=agents_type,
        agents_batch=agents_batch,
        lanes=lanes,
        lanes_mask=lanes_mask,
        lanes_batch=lanes_batch,
        lane_is_start=lane_is_start,
        lane_visit=lane_visit,
        succ_edge_index=succ_edge_index,
        prox_edge_index=prox_edge_index,
        agent_lane_edge_index=agent_lane_edge_index,
        cand=cand,
        cand_mask=cand_mask,
        cand_label=cand_label,
        cand_agent=cand_agent,
        cand_agent_mask=cand_agent_mask,
        vec=vec,
        vec_batch=vec_batch,
        vec_label=vec_label,
    )
