"""Small building blocks shared by the member families (no family's own design here).

Contract: modules map tensors to tensors with the shapes in their docstrings; constants are
the units every family works in (POSITION_SCALE, STEP_SECONDS) and the probability floor of
a proposal (MIN_MASS).

Dropout lives only in ``nn.Dropout`` modules (see ``maybe_dropout``) so that
MC-dropout prediction can switch exactly those modules to train mode; PyTorch's
fused attention/GAT dropout would follow their parent's mode instead.
"""

from __future__ import annotations

import torch
from torch import nn

# Inputs are metres and m/s; dividing by this keeps encoder inputs near unit scale and
# lets output heads predict in tens of metres.
POSITION_SCALE = 10.0
NEG_INF = -1e9  # finite, so a fully masked row gives a uniform softmax instead of NaN
STEP_SECONDS = 0.5  # 2 Hz futures
MIN_MASS = 1e-4  # probability floor of a proposal: ensembles read zero weight as padding
EXACT_CDIST = "donot_use_mm_for_euclid_dist"  # torch.cdist's differences, not |a|² - 2ab + |b|²
# The numba kernels of models/cpu_kernels.py on CPU; False runs their torch references there
# too (the same values: bench/bench_kernels.py times the two side by side).
CPU_KERNELS = True
CPU_DTYPES = (torch.float32, torch.float64)  # what the kernels are compiled for


def maybe_dropout(p: float) -> nn.Module:
    """``nn.Dropout(p)`` when p > 0; otherwise an identity, so p = 0 adds no module to toggle."""
    return nn.Dropout(p) if p > 0 else nn.Identity()


class MLP(nn.Sequential):
    """Linear -> ReLU -> (dropout) -> Linear."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, dropout: float = 0.0):
        super().__init__(
            nn.Linear(in_dim, hidden), nn.ReLU(), maybe_dropout(dropout), nn.Linear(hidden, out_dim)
        )

    def after_first(self, pre: torch.Tensor) -> torch.Tensor:
        """The layers after the first Linear, on its output ``pre`` (see concat_linear)."""
        for layer in list(self)[1:]:
            pre = layer(pre)
        return pre


def scale_motion(x: torch.Tensor) -> torch.Tensor:
    """Normalise agent-state features (x, y, speed, accel, yaw_rate): positions and speed /10."""
    scale = x.new_tensor([POSITION_SCALE, POSITION_SCALE, POSITION_SCALE, 1.0, 1.0])
    return x / scale


def with_mask_channel(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Zero the invalid steps and append the validity flag as one more feature."""
    m = mask.unsqueeze(-1).to(x.dtype)
    return torch.cat([x * m, m], dim=-1)


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for an integer index of any shape: rows of x [N, ...] -> [*index, ...].

    The same values as advanced indexing, through index_select: on CPU several times faster
    forward, and its backward adds rows (index_add) where indexing's sorts them first."""
    return x.index_select(0, index.reshape(-1)).view(*index.shape, *x.shape[1:])


def concat_linear(linear: nn.Linear, parts: list[tuple[torch.Tensor, torch.Tensor | None]]):
    """``linear(cat([gather_rows(x, index) for x, index in parts], -1))`` without building
    the concatenation: the layer is linear, so each part meets its own block of the weight
    once per row of x and is gathered after (index None: x is used as it is). Parts whose
    rows repeat (a target per edge, a traversal per sample) are projected once."""
    widths = [x.shape[-1] for x, _ in parts]
    out = linear.bias
    for weight, (x, index) in zip(linear.weight.split(widths, dim=1), parts):
        projected = x @ weight.T
        out = out + (projected if index is None else gather_rows(projected, index))
    return out


def last_valid(seq: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """seq [N, L, D] at each row's last valid step (the first step where a row has none)."""
    steps = torch.arange(mask.shape[1], device=mask.device)
    idx = torch.where(mask, steps, torch.zeros_like(steps)).amax(dim=1)
    return seq.gather(1, idx.view(-1, 1, 1).expand(-1, 1, seq.shape[2])).squeeze(1)


class ConvLSTMEncoder(nn.Module):
    """1-D convolution over time followed by an LSTM (the LaPred encoders)."""

    def __init__(self, in_dim: int, hidden: int, kernel: int = 3, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv1d(in_dim, hidden, kernel, stride=stride, padding=kernel // 2)
        self.lstm = nn.LSTM(hidden, hidden, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, L, F] -> [N, hidden]
        if x.shape[0] == 0:
            return x.new_zeros(0, self.lstm.hidden_size)
        h = torch.relu(self.conv(x.transpose(1, 2))).transpose(1, 2)
        _, (last, _) = self.lstm(h)
        return last[-1]


class GRUEncoder(nn.Module):
    """GRU over a masked sequence, read at each row's last valid step (the PGP encoders)."""

    def __init__(self, in_dim: int, hidden: int, embedding: int | None = None):
        super().__init__()
        embedding = embedding or hidden  # the input embedding's width (PGP's: 16)
        self.embed = nn.Linear(in_dim, embedding)
        self.gru = nn.GRU(embedding, hidden, batch_first=True)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if x.shape[0] == 0:
            return x.new_zeros(0, self.gru.hidden_size)
        out, _ = self.gru(torch.relu(self.embed(x)))
        return last_valid(out, mask)


class PolylineEncoder(nn.Module):
    """VectorNet-style: a shared MLP per point, max-pooled over valid points, then a second
    MLP on [point, pooled] pooled again (the LAformer encoders)."""

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.point = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU())
        self.refine = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU())

    @staticmethod
    def _pool(h: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return h.masked_fill(~mask.unsqueeze(-1), NEG_INF).amax(dim=1) * mask.any(1, keepdim=True)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:  # -> [N, hidden]
        h = self.point(x)
        pooled = self._pool(h, mask)
        h = self.refine(torch.cat([h, pooled.unsqueeze(1).expand_as(h)], dim=-1))
        return self._pool(h, mask)


class CrossAttention(nn.Module):
    """Single-head scaled dot-product attention with a key mask and residual update.

    queries [B, Q, D], keys [B, K, D], key_mask [B, K] bool. Rows with no valid key get
    no update (their residual branch is zeroed).
    """

    def __init__(self, dim: int, dropout: float = 0.0):
        super().__init__()
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.attn_drop = maybe_dropout(dropout)
        self.norm = nn.LayerNorm(dim)
        self.scale = dim**-0.5

    def forward(self, queries, keys, key_mask):
        scores = torch.einsum("bqd,bkd->bqk", self.q(queries), self.k(keys)) * self.scale
        scores = scores.masked_fill(~key_mask.unsqueeze(1), NEG_INF)
        weights = self.attn_drop(torch.softmax(scores, dim=-1))
        update = self.out(torch.einsum("bqk,bkd->bqd", weights, self.v(keys)))
        update = update * key_mask.any(dim=1).view(-1, 1, 1).to(update.dtype)
        return self.norm(queries + update)


class ModeHeads(nn.Module):
    """K independent two-layer MLPs, evaluated together with batched matrix products."""

    def __init__(
        self, num_modes: int, in_dim: int, hidden: int, out_dim: int, dropout: float = 0.0
    ):
        super().__init__()
        self.w1 = nn.Parameter(torch.randn(num_modes, in_dim, hidden) * in_dim**-0.5)
        self.b1 = nn.Parameter(torch.zeros(num_modes, hidden))
        self.w2 = nn.Parameter(torch.randn(num_modes, hidden, out_dim) * hidden**-0.5)
        self.b2 = nn.Parameter(torch.zeros(num_modes, out_dim))
        self.drop = maybe_dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, in] (shared by all heads) or [B, K, in] (one input per head) -> [B, K, out]."""
        if x.dim() == 2:
            x = x.unsqueeze(1).expand(-1, self.w1.shape[0], -1)
        h = torch.relu(torch.einsum("bki,kih->bkh", x, self.w1) + self.b1)
        return torch.einsum("bkh,kho->bko", self.drop(h), self.w2) + self.b2


def ade(traj: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean displacement of each mode: traj [B, N, T, 2], gt [B, T, 2] -> [B, N]."""
    return (traj - gt.unsqueeze(1)).norm(dim=-1).mean(dim=-1)


def weighted_sum(terms: dict[str, torch.Tensor], weights: object) -> torch.Tensor:
    """Each loss term times its weight, the ``w_<term>`` attribute of ``weights`` (a loss's
    settings), summed in the terms' order."""
    return sum(getattr(weights, f"w_{name}") * value for name, value in terms.items())


def pick_mode(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x [B, N, ...] at mode index [B] -> [B, ...]."""
    return x[torch.arange(x.shape[0], device=x.device), index]


def batched_kmeans(
    points: torch.Tensor, k: int, iters: int = 10, starts: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lloyd's k-means on every sample at once.

    points [B, S, D] -> (assign [B, S], size [B, k], centres [B, k, D]).

    Starts from ``starts`` [B, k, D] when given, else from farthest points (deterministic
    given the points); a cluster that empties keeps its previous centre. Runs without
    gradients: callers recompute the centres from the assignment so that gradients flow
    through the member points. On CPU the rounds run in numba (models/cpu_kernels.py,
    the same iterates); ``lloyd_rounds`` is the torch reference and the GPU path.
    """
    with torch.no_grad():
        k = min(k, points.shape[1])
        c = starts.detach()[:, :k] if starts is not None else farthest_starts(points, k)
        if CPU_KERNELS and points.device.type == "cpu" and points.dtype in CPU_DTYPES:
            from models.cpu_kernels import lloyd_from_starts  # numba: import when used

            return lloyd_from_starts(points, c, iters)
        return lloyd_rounds(points, c, iters)


def farthest_starts(points: torch.Tensor, k: int) -> torch.Tensor:
    """Each sample's first point, then repeatedly the point farthest from those chosen."""
    rows = torch.arange(points.shape[0], device=points.device)
    centres = [points[:, 0]]
    nearest = torch.cdist(points, centres[0].unsqueeze(1)).squeeze(-1)
    for _ in range(1, k):
        centres.append(points[rows, nearest.argmax(dim=1)])
        step = torch.cdist(points, centres[-1].unsqueeze(1)).squeeze(-1)
        nearest = torch.minimum(nearest, step)
    return torch.stack(centres, dim=1)  # [B, k, D]


def lloyd_rounds(
    points: torch.Tensor, c: torch.Tensor, iters: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lloyd's rounds from centres c [B, k, D] until no sample's assignment changes."""
    B, S, D = points.shape
    k = c.shape[1]
    ones = points.new_ones(B, S)
    previous = None
    for done in range(iters + 1):
        # Exact distances (no matrix-product expansion): at these sizes also the faster.
        assign = torch.cdist(points, c, compute_mode=EXACT_CDIST).argmin(dim=-1)
        size = points.new_zeros(B, k).scatter_add_(1, assign, ones)
        if done == iters or (previous is not None and torch.equal(assign, previous)):
            break  # converged: the centres would not move again
        previous = assign
        index = assign.unsqueeze(-1).expand(-1, -1, D)
        sums = points.new_zeros(B, k, D).scatter_add_(1, index, points)
        c = torch.where(size.unsqueeze(-1) > 0, sums / size.clamp(min=1).unsqueeze(-1), c)
    return assign, size.long(), c


def nearest_points(queries: torch.Tensor, centres: torch.Tensor):
    """Each query's nearest centre in its own sample: queries [B, Q, 2], centres [B, V, 2]
    (V >= 1) -> (squared distance [B, Q], index [B, Q]; the first on ties). No gradients.
    On CPU in numba (models/cpu_kernels.py, the same values); ``nearest_points_torch`` is
    the reference and the GPU path."""
    with torch.no_grad():
        if CPU_KERNELS and queries.device.type == "cpu" and queries.dtype in CPU_DTYPES:
            from models.cpu_kernels import nearest_points as kernel  # numba: import when used

            return kernel(queries, centres)
        return nearest_points_torch(queries, centres)


def nearest_points_torch(queries: torch.Tensor, centres: torch.Tensor, chunk: int = 16):
    """``nearest_points`` in torch, ``chunk`` queries at a time so that [B, chunk, V] stays
    small."""
    cx, cy = centres[..., 0].unsqueeze(1), centres[..., 1].unsqueeze(1)  # [B, 1, V]
    squared, index = [], []
    for part in queries.split(chunk, dim=1):
        dx, dy = part[..., 0:1] - cx, part[..., 1:2] - cy
        d2, nearest = (dx * dx + dy * dy).min(-1)
        squared.append(d2)
        index.append(nearest)
    return torch.cat(squared, 1), torch.cat(index, 1)


def cluster_means(points: torch.Tensor, assign: torch.Tensor, k: int) -> torch.Tensor:
    """Differentiable centres: points [B, S, D], assign [B, S] -> [B, k, D] (zeros if empty)."""
    one_hot = torch.nn.functional.one_hot(assign, k).to(points.dtype)
    size = one_hot.sum(dim=1).clamp(min=1).unsqueeze(-1)
    return torch.einsum("bsk,bsd->bkd", one_hot, points) / size
