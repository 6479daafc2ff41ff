"""LAformer-style member: temporally dense lane scoring picks the routes a GRU decodes along.

Agents (target first) and short lane vectors are polyline-encoded, then exchange
information by agent-to-lane and lane-to-agent cross attention. For every future step the
lane vectors are scored against the target (trained on the dense per-step lane label).
The candidate lane paths are the routes: at each step a candidate collects the score mass
of the vectors lying along it, so a route is probable when the scoring expects the target
on it step after step, and that step's vectors (weighted by their scores) are the context
the decoder sees at that step. Per candidate, a GRU decodes J modes step by step, each
step a speed and lateral offset along the path (models.paths) plus a Laplace scale on the
decoded xy; its initial state also sees the road ahead (path_cues: curves, the leader)
and what comes up along the route (route_events: the next branching, junction and stop
line), the cues for where drivers slow down. A scorer gives each mode's probability
given its route. An optional second stage refines the whole speed profile. The N
proposals are the most probable (route, mode) pairs under p(route) p(mode | route), with
near-duplicates folded together.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.utils import to_dense_batch

from data.batch import FUTURE_STEPS, SceneBatch
from models.base import MemberModule, MemberOutput
from models.laformer import (
    TARGET_TYPE,
    VectorEncoder,
    agent_points,
    laplace_nll,
    vector_points,
    vectors_in_reach,
)
from models.layers import (
    MLP,
    NEG_INF,
    POSITION_SCALE,
    CrossAttention,
    PolylineEncoder,
    maybe_dropout,
)
from models.paths import (
    CUE_FEATURES,
    MOTION_FEATURES,
    STEP_SECONDS,
    arclength,
    decode_along,
    inverse_softplus,
    path_cues,
    project,
    recent_motion,
    right_lanes,
    select_diverse,
    straight_path,
)

_MASS_FLOOR = 1e-4  # keeps log(score mass) finite on a route the scoring ignores


@dataclass
class LAformerOutput(MemberOutput):
    loc: torch.Tensor  # [B, N, T, 2] first-stage Laplace locations of the proposals (metres)
    scale: torch.Tensor  # [B, N, T, 2] their Laplace scales (metres)
    lane_log_prob: torch.Tensor  # [B, T, Vmax] per-step distribution over lane vectors
    lane_mask: torch.Tensor  # [B, Vmax] real (unpadded) vectors
    route_logits: torch.Tensor  # [B, C] candidate routes, unusable ones at NEG_INF
    mode_logits: torch.Tensor  # [B, C, J] log p(mode | route), unnormalised
    pair_loc: torch.Tensor  # [B, C, J, T, 2] first-stage trajectory of every (route, mode)
    pair_scale: torch.Tensor  # [B, C, J, T, 2]
    pair_traj: torch.Tensor  # [B, C, J, T, 2] after refinement (= pair_loc without it)
    pair_lateral: torch.Tensor  # [B, C, J, T] offsets from the path
    paths: torch.Tensor  # [B, C, P, 2] the routes decoded along
    usable: torch.Tensor  # [B, C] routes that exist (the straight path where none does)


@torch.no_grad()
def vectors_on_paths(
    paths: torch.Tensor,
    centres: torch.Tensor,
    yaws: torch.Tensor,
    mask: torch.Tensor,
    radius: float,
    max_angle: float = 0.8,
) -> torch.Tensor:
    """Which points (centres [R, V, 2], headings yaws [R, V], valid mask [R, V]; lane
    vectors or lane poses) lie along each path [R, P, 2]: within `radius` metres of one of
    its points and heading its way (within `max_angle` rad), so that a lane crossing the
    path in a junction does not count as being on it. Returns (on [R, V] bool, arclength
    [R, V] of the nearest path point)."""
    dist, nearest = torch.cdist(paths, centres).min(dim=1)  # [R, V]
    tangent = torch.diff(paths, dim=1, append=paths[:, -1:] * 2 - paths[:, -2:-1])
    heading = torch.atan2(-tangent[..., 0], tangent[..., 1])  # 0 along +y, positive left
    turn = torch.remainder(yaws - heading.gather(1, nearest) + torch.pi, 2 * torch.pi) - torch.pi
    on = (dist <= radius) & (turn.abs() <= max_angle) & mask
    return on, arclength(paths)[0].gather(1, nearest)


EVENT_FEATURES = 6
_EVENT_HORIZON = 100.0  # metres; events further ahead count as absent


def _first_ahead(on: torch.Tensor, s: torch.Tensor, s0: torch.Tensor, slack: float):
    """(present [R], distance [R]) of the nearest marked point at most `slack` metres
    behind the target's position s0 [R] on its path (distances clamp at zero)."""
    ahead = on & (s >= s0.unsqueeze(1) - slack)
    dist = torch.where(ahead, (s - s0.unsqueeze(1)).clamp_min(0.0), torch.full_like(s, 1e4))
    dist = dist.amin(1) if dist.shape[1] else s0.new_full(s0.shape, 1e4)
    present = dist < _EVENT_HORIZON
    return present, torch.where(present, dist, torch.zeros_like(dist))


@torch.no_grad()
def route_events(
    paths: torch.Tensor,
    others: torch.Tensor,
    others_mask: torch.Tensor,
    in_junction: torch.Tensor,
    vec_s: torch.Tensor,
    stop_on: torch.Tensor,
    stop_s: torch.Tensor,
    radius: float,
) -> torch.Tensor:
    """[R, EVENT_FEATURES]: what comes up along each route path [R, P, 2] (presence and
    distance / 20 m): the next branching, where another candidate of the same sample
    (others [R, C, P, 2], others_mask [R, C]) that runs with this one at the target leaves
    it (drivers slow down while undecided before a junction with a choice); the next
    junction (on-path lane vectors flagged in_junction [R, V] at arclengths vec_s); the
    next stop line (on-path stop-line poses stop_on [R, S] at stop_s)."""
    R, P, _ = paths.shape
    s0, _ = project(paths, paths.new_zeros(R, 2))
    cum = arclength(paths)[0]  # [R, P]
    C = others.shape[1]
    gap = torch.cdist(paths, others.flatten(1, 2)).view(R, P, C, P).amin(-1)  # [R, P, C]
    together = gap <= radius
    here = (cum - s0.unsqueeze(1)).abs().argmin(1)  # the path point nearest the target
    shared_now = together[torch.arange(R, device=paths.device), here] & others_mask  # [R, C]
    apart = ~together & (cum > s0.unsqueeze(1)).unsqueeze(-1) & shared_now.unsqueeze(1)
    branch_on = apart.transpose(1, 2).flatten(1)  # [R, C * P]
    branch_s = cum.unsqueeze(1).expand(R, C, P).flatten(1)
    events = [
        _first_ahead(branch_on, branch_s, s0, 0.0),
        _first_ahead(in_junction, vec_s, s0, 3.0),
        _first_ahead(stop_on, stop_s, s0, 1.0),
    ]
    scale = 20.0
    return torch.stack(
        [x for present, dist in events for x in (present.to(paths.dtype), dist / scale)], -1
    )


class LAformerPathMember(MemberModule):
    def __init__(
        self,
        decoder: str = "path",
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 3e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        modes_per_route: int = 8,
        refine: bool = True,
        temperature: float = 1.0,
        on_path_radius: float = 1.5,
        lane_tolerance: float = 1.0,
        nms_distance: float = 2.0,
        shortlist: int = 30,
        vector_behind: float = 5.0,
        vector_side: float = 35.0,
        w_laplace: float = 1.0,
        w_mode: float = 0.5,
        w_route: float = 0.5,
        w_lane: float = 0.5,
        w_refine: float = 1.0,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        self.check_decoder(decoder, "path")
        D, J = hidden, modes_per_route
        self.modes_per_route = J
        self.shortlist = max(shortlist, num_modes)
        self.vector_reach = (vector_behind, vector_side)
        self.weights = dict(
            laplace=w_laplace, mode=w_mode, route=w_route, lane=w_lane, refine=w_refine
        )

        self.agent_enc = PolylineEncoder(6, D)
        self.agent_type = nn.Embedding(3, D)
        self.lane_enc = VectorEncoder(7, D)
        self.enc_drop = maybe_dropout(dropout)
        self.agent_to_lane = CrossAttention(D, dropout)
        self.lane_to_agent = CrossAttention(D, dropout)
        # Temporally dense lane scoring: one query per future step.
        self.step_embed = nn.Embedding(FUTURE_STEPS, D)
        self.score_q, self.score_k = nn.Linear(D, D), nn.Linear(D, D)
        # Routes: the dense evidence (how much score mass each step puts on the route)
        # plus a learned correction from what lies along the route.
        route_dim = 2 * D + CUE_FEATURES + EVENT_FEATURES + FUTURE_STEPS
        self.route_embed = MLP(route_dim, D, D, dropout)
        self.route_correction = nn.Linear(D, 1)
        self.dense_weight = nn.Parameter(torch.tensor(1.0))
        # GRU decoder, one sequence per (route, mode).
        self.mode_embed = nn.Embedding(J, D)
        init_dim = 3 * D + CUE_FEATURES + EVENT_FEATURES + MOTION_FEATURES
        self.dec_init = nn.Linear(init_dim, D)
        self.decoder = nn.GRU(D + 1, D, batch_first=True)
        self.dec_drop = maybe_dropout(dropout)
        self.dec_out = nn.Linear(D, 4)  # speed residual, lateral, two Laplace scales
        self.mode_scorer = MLP(2 * D + 2 * FUTURE_STEPS, D, 1, dropout)
        steps = torch.arange(1, FUTURE_STEPS + 1, dtype=torch.float32) * STEP_SECONDS
        self.register_buffer("step_times", steps, persistent=False)
        if refine:
            self.refiner = MLP(2 * D + 2 * FUTURE_STEPS, 2 * D, 2 * FUTURE_STEPS, dropout)
            nn.init.zeros_(self.refiner[-1].weight)  # starts as the identity refinement
            nn.init.zeros_(self.refiner[-1].bias)

    # -- encoders ------------------------------------------------------------
    def _encode(self, batch: SceneBatch, keep: torch.Tensor):
        B = batch.size
        target = self.agent_enc(agent_points(batch.hist), batch.hist_mask)
        target = target + self.agent_type.weight[TARGET_TYPE]
        others = self.agent_enc(agent_points(batch.agents), batch.agents_mask)
        others = others + self.agent_type(batch.agents_type)
        others, others_mask = to_dense_batch(others, batch.agents_batch, batch_size=B)
        agents = self.enc_drop(torch.cat([target.unsqueeze(1), others], dim=1))
        # The target row is always attendable (zeros when it has no valid past).
        agents_mask = torch.cat([others_mask.new_ones(B, 1), others_mask], dim=1)

        lanes = self.lane_enc(vector_points(batch.vec[keep]))
        lanes, lane_mask = to_dense_batch(self.enc_drop(lanes), batch.vec_batch[keep], batch_size=B)
        lanes = self.agent_to_lane(lanes, agents, agents_mask)
        agents = self.lane_to_agent(agents, lanes, lane_mask)
        return agents[:, 0], lanes, lane_mask

    def _routes(self, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Candidate paths [B, C, P, 2] and which are usable [B, C]: a sample without
        candidates decodes along the straight path ahead (its slot 0)."""
        paths = torch.where(batch.cand_mask[..., None, None], batch.cand, straight_path(batch.cand))
        usable = batch.cand_mask.clone()
        usable[:, 0] |= ~batch.cand_mask.any(1)
        return paths, usable

    def _events(self, batch, route_paths, rows_b, rows_c, usable, on_path, vec_s, vec_junction):
        """route_events for the packed routes: branchings against the sample's other
        routes, junctions from the on-path lane vectors, stop lines from the lane poses."""
        others_mask = usable[rows_b].clone()
        others_mask[torch.arange(rows_b.shape[0], device=rows_b.device), rows_c] = False
        flagged = batch.lanes[..., 3] > 0.5  # lane poses on a stop line
        pose_batch = batch.lanes_batch.unsqueeze(1).expand_as(flagged)[flagged]
        poses, pose_mask = to_dense_batch(batch.lanes[flagged], pose_batch, batch_size=batch.size)
        stop_on, stop_s = vectors_on_paths(
            route_paths,
            poses[rows_b, :, :2],
            poses[rows_b, :, 2],
            pose_mask[rows_b],
            self.hparams.on_path_radius,
        )
        return route_events(
            route_paths,
            batch.cand[rows_b],
            others_mask,
            on_path & vec_junction[rows_b],
            vec_s,
            stop_on,
            stop_s,
            self.hparams.on_path_radius,
        )

    # -- forward ---------------------------------------------------------------
    def forward(self, batch: SceneBatch) -> LAformerOutput:
        keep = vectors_in_reach(batch, *self.vector_reach)
        target, lanes, lane_mask = self._encode(batch, keep)
        B, V, D = lanes.shape
        T, J = FUTURE_STEPS, self.modes_per_route
        paths, usable = self._routes(batch)
        C = paths.shape[1]

        query = self.score_q(target).unsqueeze(1) + self.step_embed.weight.unsqueeze(0)  # [B,T,D]
        logits = torch.einsum("btd,bvd->btv", query, self.score_k(lanes)) / D**0.5
        lane_log_prob = torch.log_softmax(logits.masked_fill(~lane_mask.unsqueeze(1), NEG_INF), -1)

        # Score mass each step puts on each route, and that step's context along it.
        # Per vector: centre, heading (of its middle point) and in-junction flag.
        vec = batch.vec[keep]
        table = torch.cat([vec[:, :, :2].mean(dim=1), vec[:, 2, 5:6], vec[:, 2, 4:5]], dim=-1)
        table, _ = to_dense_batch(table, batch.vec_batch[keep], batch_size=B)
        vec_xy, vec_yaw, vec_junction = table[..., :2], table[..., 2], table[..., 3] > 0.5
        # Only usable routes are decoded: pack them into rows [R].
        rows_b, rows_c = usable.nonzero(as_tuple=True)
        route_paths = paths[rows_b, rows_c]
        on_path, vec_s = vectors_on_paths(
            route_paths,
            vec_xy[rows_b],
            vec_yaw[rows_b],
            lane_mask[rows_b],
            self.hparams.on_path_radius,
        )
        events = self._events(
            batch, route_paths, rows_b, rows_c, usable, on_path, vec_s, vec_junction
        )
        weight = lane_log_prob.exp()[rows_b] * on_path.unsqueeze(1)  # [R, T, V]
        mass = weight.sum(-1)  # [R, T]
        context = torch.bmm(weight, lanes[rows_b]) / mass.clamp_min(_MASS_FLOOR).unsqueeze(-1)
        log_mass = mass.clamp_min(_MASS_FLOOR).log()

        last = batch.cand_agent[rows_b, rows_c, -1]
        has_leader = batch.cand_agent_mask[rows_b, rows_c, -1] & batch.cand_mask[rows_b, rows_c]
        cues = path_cues(route_paths, last[:, :2], last[:, 2], has_leader)
        route = self.route_embed(
            torch.cat([target[rows_b], context.mean(1), cues, events, log_mass / 5.0], dim=-1)
        )
        route_score = self.dense_weight * log_mass.mean(-1) + self.route_correction(route)[:, 0]
        route_logits = paths.new_full((B, C), NEG_INF)
        route_logits[rows_b, rows_c] = route_score

        # GRU decoder over every (route, mode): per step, that step's context on the route.
        R = rows_b.shape[0]
        motion = recent_motion(batch)[rows_b]
        static = torch.cat([target[rows_b], route, cues, events, motion], dim=-1)
        modes = self.mode_embed.weight
        h0 = torch.tanh(
            self.dec_init(
                torch.cat([static.unsqueeze(1).expand(R, J, -1), modes.expand(R, J, D)], -1)
            )
        )
        steps_in = torch.cat([context, log_mass.unsqueeze(-1) / 5.0], dim=-1)
        steps_in = steps_in.unsqueeze(1).expand(R, J, T, D + 1).reshape(R * J, T, D + 1)
        hidden, last_h = self.decoder(steps_in, h0.reshape(1, R * J, D))
        raw = self.dec_out(self.dec_drop(hidden)).view(R, J, T, 4)
        speed_now = torch.nan_to_num(batch.hist[rows_b, -1, 2], nan=0.0).clamp_min(0.0)
        pre_speed = inverse_softplus(speed_now).view(R, 1, 1) + raw[..., 0]
        lateral = 4.0 * torch.tanh(raw[..., 1] / 4.0)
        route_paths = route_paths.unsqueeze(1).expand(R, J, -1, -1)
        travelled = F.softplus(pre_speed).cumsum(-1) * STEP_SECONDS
        loc = decode_along(route_paths, travelled, lateral)
        scale = F.softplus(raw[..., 2:]) + 0.05

        summary = self.dec_drop(last_h[0].view(R, J, D))
        # Each mode's profile, absolute and against keeping the current speed.
        keep_speed = speed_now.view(R, 1, 1) * self.step_times
        profile = torch.cat([travelled.detach(), travelled.detach() - keep_speed], -1)
        score_in = torch.cat(
            [summary, route.unsqueeze(1).expand(R, J, D), profile / POSITION_SCALE], -1
        )
        mode_score = self.mode_scorer(score_in).squeeze(-1)  # [R, J]

        traj, refined_lateral = loc, lateral
        if self.hparams.refine:  # second stage: a residual on the whole speed profile and offsets
            refine_in = torch.cat(
                [
                    summary,
                    route.unsqueeze(1).expand(R, J, D),
                    travelled / POSITION_SCALE,
                    lateral,
                ],
                dim=-1,
            )
            delta = self.refiner(refine_in).view(R, J, 2, T)
            refined_travelled = F.softplus(pre_speed + delta[:, :, 0]).cumsum(-1) * STEP_SECONDS
            refined_lateral = lateral + delta[:, :, 1]
            traj = decode_along(route_paths, refined_travelled, refined_lateral)

        def scatter(x: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
            out = x.new_full((B, C, *x.shape[1:]), fill)
            out[rows_b, rows_c] = x
            return out

        pair_traj, pair_logits = scatter(traj), scatter(mode_score)
        joint = F.log_softmax(route_logits, -1).unsqueeze(-1) + F.log_softmax(pair_logits, -1)
        joint = joint.masked_fill(~usable.unsqueeze(-1), NEG_INF)
        # Diversity among the most probable pairs only (pairwise distances are quadratic).
        shortlist = joint.flatten(1).topk(min(self.shortlist, C * J), dim=-1).indices
        flat_traj = pair_traj.flatten(1, 2).detach()
        short_traj = flat_traj.gather(1, shortlist.view(B, -1, 1, 1).expand(-1, -1, T, 2))
        pick, prob = select_diverse(
            short_traj,
            joint.flatten(1).gather(1, shortlist),
            self.num_modes,
            self.hparams.nms_distance,
        )
        pick = shortlist.gather(1, pick)

        def proposals(x: torch.Tensor) -> torch.Tensor:
            flat = x.flatten(1, 2)
            return flat.gather(1, pick.view(B, -1, 1, 1).expand(-1, -1, T, 2))

        pair_loc, pair_scale = scatter(loc), scatter(scale, 1.0)
        return LAformerOutput(
            traj=proposals(pair_traj),
            prob=prob,
            loc=proposals(pair_loc),
            scale=proposals(pair_scale),
            lane_log_prob=lane_log_prob,
            lane_mask=lane_mask,
            route_logits=route_logits,
            mode_logits=pair_logits,
            pair_loc=pair_loc,
            pair_scale=pair_scale,
            pair_traj=pair_traj,
            pair_lateral=scatter(refined_lateral),
            paths=paths,
            usable=usable,
        )

    # -- losses ------------------------------------------------------------------
    def losses(self, batch: SceneBatch, out: LAformerOutput) -> dict[str, torch.Tensor]:
        B, C, J, T, _ = out.pair_loc.shape
        rows = torch.arange(B, device=out.pair_loc.device)
        # Right routes: the ones the ground truth follows (the labelled one always counts);
        # where none is right every usable route may win.
        right = right_lanes(batch, out.paths, self.hparams.lane_tolerance)
        has_right = right.any(1)
        allowed = torch.where(has_right[:, None], right, out.usable)

        def winner(traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            err = (traj.detach() - batch.gt[:, None, None]).norm(dim=-1).mean(-1)  # [B, C, J]
            err = err.masked_fill(~allowed.unsqueeze(-1), float("inf"))
            best = err.flatten(1).argmin(1)
            return best // J, best % J, err

        lane, head, _ = winner(out.pair_loc)
        laplace = laplace_nll(
            out.pair_loc[rows, lane, head], out.pair_scale[rows, lane, head], batch.gt
        )

        # Soft cross-entropy over the modes of the winning route: closer modes, more mass.
        r_lane, r_head, err = winner(out.pair_traj)
        soft = torch.softmax(-err[rows, r_lane] / self.hparams.temperature, dim=-1)
        mode = -(soft * F.log_softmax(out.mode_logits[rows, r_lane], -1)).sum(-1).mean()

        if has_right.any():
            log_p = F.log_softmax(out.route_logits[has_right], -1)
            route = -torch.logsumexp(log_p.masked_fill(~right[has_right], NEG_INF), -1).mean()
        else:
            route = out.route_logits.sum() * 0.0

        keep = vectors_in_reach(batch, *self.vector_reach)
        label_v, _ = to_dense_batch(
            batch.vec_label[keep], batch.vec_batch[keep], batch_size=B
        )  # [B,V,T]
        label_v = label_v.transpose(1, 2).to(out.lane_log_prob.dtype)  # [B, T, V]
        has_label = label_v.sum(-1) > 0
        if has_label.any():
            dense = -(label_v * out.lane_log_prob).sum(-1)[has_label].mean()
        else:
            dense = out.lane_log_prob.sum() * 0.0
        terms = dict(laplace=laplace, mode=mode, route=route, lane=dense)
        if self.hparams.refine:
            # In metres with a 1 m knee: L1-like on the errors that decide a miss (> 2 m).
            terms["refine"] = F.smooth_l1_loss(out.pair_traj[rows, r_lane, r_head], batch.gt)
        terms["loss"] = sum(self.weights[name] * value for name, value in terms.items())
        return terms
