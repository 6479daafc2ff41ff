"""LAformer's attention blocks: multi-head transformer decoder layers (post-norm, as
``torch.nn.TransformerDecoderLayer``) over the lane vectors of a batch, packed.

Contract: ``LaneGroups.of(batch_index, B)`` lays out packed rows [N, D] (sorted by sample)
as a few padded groups of samples with similar row counts: ``pad`` -> per group
[b, L, D], ``unpad`` -> [N, D]. Self-attention over all lane vectors of a sample costs
their number squared; padded to the batch's largest sample it would cost three times
what the samples need, in four groups 1.4 times (measured on the demo world).
``DecoderLayer`` is self-attention, cross-attention to a memory, feed-forward, each a
residual branch then a LayerNorm: ``LaneLayer`` with the lane vectors as its queries (a
per-sample set as memory), ``SetLayer`` with a per-sample set (agents, the target) as its
queries (another set, or the lane vectors, as memory). Dropout lives in
nn.Dropout modules on the branches (models/layers.py: MC dropout toggles exactly those),
so the attention weights themselves are not dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from common.errors import ModelError
from models.layers import NEG_INF, maybe_dropout

GROUPS = 4  # padded groups of samples for lane attention (see the module's docstring)


@dataclass
class LaneGroups:
    batch: torch.Tensor  # [N] the sample of each packed row
    samples: list[torch.Tensor]  # per group [b] its samples (by descending row count)
    index: list[torch.Tensor]  # per group [b, L] packed row of each slot (N: padding)
    mask: list[torch.Tensor]  # per group [b, L] real slots
    unpad_index: torch.Tensor  # [N] each packed row's slot in the groups, concatenated
    dense_mask: torch.Tensor  # [B, Lmax] real rows of each sample, padded to the largest

    @classmethod
    def of(cls, batch_index: torch.Tensor, size: int, groups: int = GROUPS) -> LaneGroups:
        counts = torch.bincount(batch_index, minlength=size)
        start = torch.cumsum(counts, 0) - counts
        order = torch.argsort(counts, descending=True, stable=True)
        n = batch_index.shape[0]
        samples, index, mask, slots, offset = [], [], [], torch.empty_like(batch_index), 0
        for chunk in order.tensor_split(min(groups, size)) if size else []:
            width = int(counts[chunk[0]]) if chunk.numel() else 0
            if width == 0:  # no lane vectors in these samples: nothing to attend
                continue
            steps = torch.arange(width, device=batch_index.device)
            real = steps < counts[chunk].unsqueeze(1)  # [b, L]
            rows = start[chunk].unsqueeze(1) + steps
            samples.append(chunk)
            index.append(torch.where(real, rows, torch.full_like(rows, n)))
            mask.append(real)
            slots[rows[real]] = offset + torch.nonzero(real.flatten(), as_tuple=True)[0]
            offset += real.numel()
        width = int(counts.max()) if size and n else 0
        dense_mask = torch.arange(width, device=batch_index.device) < counts.unsqueeze(1)
        return cls(batch_index, samples, index, mask, slots, dense_mask)

    def pad(self, rows: torch.Tensor) -> list[torch.Tensor]:
        """[N, D] -> per group [b, L, D] (zeros in the padding)."""
        padded = torch.cat([rows, rows.new_zeros(1, rows.shape[-1])])
        return [padded[index] for index in self.index]

    def unpad(self, groups: list[torch.Tensor]) -> torch.Tensor:
        """per group [b, L, D] -> [N, D] (N > 0)."""
        return torch.cat([g.flatten(0, 1) for g in groups])[self.unpad_index]

    def regroup(self, dense: torch.Tensor) -> list[torch.Tensor]:
        """A per-sample tensor [B, ...] -> per group [b, ...]."""
        return [dense[samples] for samples in self.samples]

    def ungroup(self, groups: list[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
        """per group [b, ...] -> [B, ...] (``like``'s shape; zeros for the samples of no
        group, those without rows)."""
        if not groups:
            return torch.zeros_like(like)
        return torch.zeros_like(like).index_put((torch.cat(self.samples),), torch.cat(groups))


class Attention(nn.Module):
    """Multi-head scaled dot-product attention: projections, heads, output projection.
    Queries with no valid key get a zero update. ``one_key``: the keys are always a single
    one, whose softmax weight is 1 whatever the query, so every head returns its projected
    value (``of_one_key``) and the query and key projections would get no gradient."""

    def __init__(self, dim: int, heads: int, one_key: bool = False):
        super().__init__()
        if dim % heads:
            raise ModelError(
                f"LAformer: {heads} attention heads do not divide hidden={dim}: set "
                "model.module.xy.encoder.heads and .aggregator.heads to divisors of hidden"
            )
        self.heads, self.one_key = heads, one_key
        if not one_key:
            self.q, self.k = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.v, self.out = nn.Linear(dim, dim), nn.Linear(dim, dim)

    def weigh(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor):
        """Projected q [b, Lq, D], k and v [b, Lk, D], key_mask [b, Lk] -> [b, Lq, D], before
        the output projection."""
        b, Lq, D = q.shape
        h = self.heads

        def split(x):
            return x.view(b, x.shape[1], h, D // h).transpose(1, 2)

        bias = torch.zeros(key_mask.shape, dtype=q.dtype, device=q.device)
        bias = bias.masked_fill(~key_mask, NEG_INF)[:, None, None, :]
        mixed = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=bias)
        mixed = mixed.transpose(1, 2).reshape(b, Lq, D)
        return mixed * key_mask.any(1).view(b, 1, 1).to(mixed.dtype)

    def forward(self, queries: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor):
        """Dense sets: queries [b, Lq, D], keys [b, Lk, D], key_mask [b, Lk]."""
        if self.one_key:
            return self.of_one_key(keys)
        mixed = self.weigh(self.q(queries), self.k(keys), self.v(keys), key_mask)
        return self.out(mixed)

    def of_one_key(self, key: torch.Tensor) -> torch.Tensor:
        """The update from a single key [.., D]."""
        return self.out(self.v(key))


class DecoderLayer(nn.Module):
    """x -> LN(x + SA(x)) -> LN(. + CA(., memory)) -> LN(. + FF(.)), FF = D -> ff -> D with
    ReLU; ``self_attention=False`` leaves out the first branch. ``one_query``: the queries
    are one row per sample (its self-attention has one key); ``one_key``: so is the memory."""

    def __init__(
        self,
        dim: int,
        heads: int,
        ff: int,
        dropout: float,
        self_attention: bool = True,
        one_query: bool = False,
        one_key: bool = False,
    ):
        super().__init__()
        self.self_attn = Attention(dim, heads, one_query) if self_attention else None
        self.cross_attn = Attention(dim, heads, one_key)
        self.ff = nn.Sequential(
            nn.Linear(dim, ff), nn.ReLU(), maybe_dropout(dropout), nn.Linear(ff, dim)
        )
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))
        self.drops = nn.ModuleList(maybe_dropout(dropout) for _ in range(3))

    def branch(self, i: int, x: torch.Tensor, update: torch.Tensor) -> torch.Tensor:
        return self.norms[i](x + self.drops[i](update))

    def finish(self, x: torch.Tensor) -> torch.Tensor:
        return self.branch(2, x, self.ff(x))


def lane_self_attention(attn: Attention, lanes: torch.Tensor, groups: LaneGroups):
    """Each lane vector [N, D] attends to every lane vector of its sample."""
    if lanes.shape[0] == 0:
        return attn.out(lanes)
    q, k, v = (groups.pad(p(lanes)) for p in (attn.q, attn.k, attn.v))
    mixed = [attn.weigh(*qkv, m) for *qkv, m in zip(q, k, v, groups.mask, strict=True)]
    return attn.out(groups.unpad(mixed))


def lanes_to_set(attn: Attention, lanes, groups: LaneGroups, keys, key_mask):
    """Each lane vector [N, D] attends to its sample's set keys [B, M, D] (mask [B, M])."""
    if lanes.shape[0] == 0:
        return attn.out(lanes)
    if attn.one_key:
        return attn.of_one_key(keys[:, 0])[groups.batch]
    q = groups.pad(attn.q(lanes))
    k, v = groups.regroup(attn.k(keys)), groups.regroup(attn.v(keys))
    mixed = [attn.weigh(*qkv, m) for *qkv, m in zip(q, k, v, groups.regroup(key_mask), strict=True)]
    return attn.out(groups.unpad(mixed))


def set_to_lanes(attn: Attention, queries, lanes, groups: LaneGroups):
    """Each row of a per-sample set [B, M, D] attends to its sample's lane vectors [N, D];
    a sample without lane vectors gets a zero update."""
    if lanes.shape[0] == 0:
        return torch.zeros_like(queries)
    q = groups.regroup(attn.q(queries))
    k, v = groups.pad(attn.k(lanes)), groups.pad(attn.v(lanes))
    mixed = [attn.weigh(*qkv, m) for *qkv, m in zip(q, k, v, groups.mask, strict=True)]
    return attn.out(groups.ungroup(mixed, queries))


class LaneLayer(DecoderLayer):
    """Lane vectors (packed [N, D]) as the queries, a per-sample set [B, M, D] (mask
    [B, M]) as the memory."""

    def forward(self, lanes, groups: LaneGroups, memory, memory_mask) -> torch.Tensor:
        x = lanes
        if self.self_attn is not None:
            x = self.branch(0, x, lane_self_attention(self.self_attn, x, groups))
        x = self.branch(1, x, lanes_to_set(self.cross_attn, x, groups, memory, memory_mask))
        return self.finish(x)


class SetLayer(DecoderLayer):
    """A per-sample set [B, Q, D] (mask [B, Q]) as the queries; the memory is another set
    (``to_set``) or the lane vectors (``to_lanes``)."""

    def attend_self(self, x, x_mask) -> torch.Tensor:
        if self.self_attn is None:
            return x
        return self.branch(0, x, self.self_attn(x, x, x_mask))

    def to_set(self, x, x_mask, memory, memory_mask) -> torch.Tensor:
        x = self.attend_self(x, x_mask)
        return self.finish(self.branch(1, x, self.cross_attn(x, memory, memory_mask)))

    def to_lanes(self, x, x_mask, lanes, groups: LaneGroups) -> torch.Tensor:
        x = self.attend_self(x, x_mask)
        return self.finish(self.branch(1, x, set_to_lanes(self.cross_attn, x, lanes, groups)))
