"""PGP's own decoder: the latent-variable model (LVM) of xy trajectories, whose samples the
modes part clusters into K modes.

Contract: ``decoder(batch, graph, traversals, draws) -> PGPOutput``. For each of the
``draws.count`` traversal samples per target an MLP regresses the xy trajectory (offsets
from the current position, metres) from [target, traversal context, z], z ~ N(0, I)
(``latent_dim``, drawn from ``draws.generator``); ``modes`` (models/pgp/modes.py: k-means
or MBRM) turns the samples into K modes. The output carries the policy's table for the
behaviour-cloning loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from common.settings import setting
from data.batch import FUTURE_STEPS, SceneBatch
from models.layers import POSITION_SCALE, concat_linear, maybe_dropout
from models.member import MemberOutput
from models.pgp.aggregator import Draws, Traversals
from models.pgp.encoder import GraphEncoding


@dataclass
class XYDecoderSettings:
    latent_dim: int = setting(5, ge=1)  # z ~ N(0, I), as in PGP
    decoder_hidden: int = setting(128, ge=1)


@dataclass
class PGPOutput(MemberOutput):
    edge_log_prob: torch.Tensor  # [Nl, 1 + max out-degree], column GOAL = stop
    edge_dest: torch.Tensor  # [Nl, 1 + max out-degree] destination node, -1 = none / goal


class LVMDecoder(nn.Module):
    def __init__(
        self,
        num_modes: int,
        hidden: int,
        dropout: float,
        settings: XYDecoderSettings,
        modes: nn.Module,
        context: int | None = None,
    ):
        super().__init__()
        self.latent_dim = settings.latent_dim
        # [target, context (the aggregator's width; None: hidden), z] -> hidden -> T xy offsets.
        width = hidden + (context or hidden) + settings.latent_dim
        self.hidden = nn.Linear(width, settings.decoder_hidden)
        self.dec_drop = maybe_dropout(dropout)
        self.out = nn.Linear(settings.decoder_hidden, 2 * FUTURE_STEPS)
        self.modes = modes

    def decode(self, target, context, inverse, z) -> torch.Tensor:
        """The LVM decoder on [target, traversal context, z] per sample -> [B * S, T * 2].

        Its first layer is linear, so it is applied to the target once per target and to
        the context once per distinct traversal (context [U, D], inverse [B * S] into it),
        then summed per sample with the z term (models.layers.concat_linear): the same
        layer, without repeating its inputs 1000 times."""
        S = z.shape[0] // target.shape[0]
        owner = torch.arange(target.shape[0], device=target.device).repeat_interleave(S)
        pre = concat_linear(self.hidden, [(target, owner), (context, inverse), (z, None)])
        hidden = F.leaky_relu(pre)
        return self.out(self.dec_drop(hidden)) * POSITION_SCALE

    def forward(
        self, batch: SceneBatch, graph: GraphEncoding, traversals: Traversals, draws: Draws
    ) -> PGPOutput:
        B, S, T = batch.size, draws.count, FUTURE_STEPS
        target = graph.target
        z = torch.randn(B * S, self.latent_dim, generator=draws.generator, device=target.device)
        samples = self.decode(target, traversals.context, traversals.inverse, z)
        traj, prob = self.modes(samples.view(B, S, T * 2), draws.generator)
        return PGPOutput(
            traj=traj,
            prob=prob,
            edge_log_prob=traversals.edge_log_prob,
            edge_dest=traversals.edge_dest,
        )
