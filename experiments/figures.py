"""The paper's pictures: Fig. 1 (proposals, Top-5, MBRM-5 over the lane map) and Fig. 2.

Map layers are read from the map expansion JSON and drawn as matplotlib patches
(experiments/README.md says why).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.collections import PatchCollection  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from common.errors import ExperimentError  # noqa: E402

METHOD_TITLES = {"topk": "Top-k", "mbrm": "MBRM (ours)", "mbrm_paper": "MBRM (paper mode)"}
MAP_LAYERS = (
    ("drivable_area", "#e6e6e6", "none"),
    ("lane", "none", "#9aa9bd"),
    ("lane_connector", "none", "#c5cedb"),
)


@lru_cache(maxsize=8)
def _map_polygons(path: str) -> dict[str, list[np.ndarray]]:
    """Exterior rings (global metres) of the drivable area, lanes and lane connectors."""
    data = json.loads(Path(path).read_text())
    nodes = {n["token"]: (n["x"], n["y"]) for n in data.get("node", [])}
    polygons = {p["token"]: p for p in data.get("polygon", [])}

    def ring(token: str) -> np.ndarray | None:
        polygon = polygons.get(token)
        if polygon is None:
            return None
        points = [nodes[t] for t in polygon.get("exterior_node_tokens", []) if t in nodes]
        return np.asarray(points, dtype=float) if len(points) >= 3 else None

    layers: dict[str, list[np.ndarray]] = {}
    for layer, _, _ in MAP_LAYERS:
        rings = []
        for record in data.get(layer, []):
            tokens = record.get("polygon_tokens") or [record.get("polygon_token")]
            rings += [r for r in (ring(t) for t in tokens if t) if r is not None]
        layers[layer] = rings
    return layers


def draw_map(ax, dataroot: Path | None, map_name: str, centre: np.ndarray, radius: float) -> None:
    if dataroot is None:
        return
    path = Path(dataroot) / "maps" / "expansion" / f"{map_name}.json"
    if not path.is_file():
        return
    layers = _map_polygons(str(path))
    low, high = centre - radius, centre + radius
    for layer, face, edge in MAP_LAYERS:
        patches = [
            Polygon(r, closed=True)
            for r in layers.get(layer, [])
            if (r.max(axis=0) >= low).all() and (r.min(axis=0) <= high).all()
        ]
        if patches:
            ax.add_collection(
                PatchCollection(patches, facecolor=face, edgecolor=edge, linewidth=0.6, zorder=0)
            )


def choose_targets(selections: dict, methods: tuple[str, str], k: int, count: int) -> list[int]:
    """Agents where the two methods' k-sets differ most (mean distance to the nearest other)."""
    a = selections[(methods[0], k)].traj
    b = selections[(methods[1], k)].traj
    ade = torch.linalg.norm(b[:, :, None] - a[:, None], dim=-1).mean(-1)  # [A, k, k]
    difference = ade.min(dim=2).values.mean(dim=1)
    return difference.argsort(descending=True)[:count].cpu().tolist()


def figure1(path: Path, pooled, selections: dict, scorer, options) -> None:
    """Rows of targets; columns: all proposals, the first method's k, the second's k."""
    methods = tuple(options.methods)
    k = options.k
    if any((m, k) not in selections for m in methods):
        tqdm.write(f"note: Fig. 1 skipped: it needs samplers {methods} at k={k}")
        return
    tokens = list(scorer.targets.tokens)
    if options.tokens == "auto":
        indices = choose_targets(selections, methods, k, options.count)
    else:
        unknown = [t for t in options.tokens if t not in tokens]
        if unknown:
            raise ExperimentError(f"figure1.tokens: {unknown[0]!r} is not a target of this split")
        indices = [tokens.index(t) for t in options.tokens]
    margin = options.radius
    fig, axes = plt.subplots(len(indices), 3, figsize=(12, 4 * len(indices)), squeeze=False)
    origin = scorer.origin.cpu().numpy()
    gt = scorer.gt.cpu().numpy() + origin[:, None]
    traj = pooled.traj.cpu().numpy() + origin[:, None, None]
    weight = pooled.weight.cpu().numpy()
    for row, i in enumerate(indices):
        start = origin[i]
        panels = [
            (f"all {traj.shape[1]} proposals", traj[i], weight[i]),
            *(
                (
                    f"{m}-{k}",
                    selections[(m, k)].traj[i].cpu().numpy() + start,
                    selections[(m, k)].prob[i].cpu().numpy(),
                )
                for m in methods
            ),
        ]
        # One view for the row: the history's end, the ground truth and the compared k-sets,
        # plus a margin (pooled proposals beyond it are context and may be clipped). Wider
        # than 2 * radius, the view shrinks to the start and the ground truth, always whole.
        points = np.concatenate([p.reshape(-1, 2) for _, p, _ in panels[1:]] + [gt[i], start[None]])
        low, high = points.min(axis=0), points.max(axis=0)
        half = float((high - low).max()) / 2 + 5.0
        if half > margin:
            truth = np.concatenate([gt[i], start[None]])
            low, high = truth.min(axis=0), truth.max(axis=0)
            half = max(margin, float((high - low).max()) / 2 + 5.0)
        centre = (low + high) / 2
        for ax, (title, paths, probs) in zip(axes[row], panels):
            draw_map(ax, scorer.targets.dataroot, scorer.targets.map_name[i], centre, half)
            alphas = np.clip(0.15 + 0.85 * probs / max(float(probs.max()), 1e-12), 0.0, 1.0)
            color = "tab:blue" if title.startswith("all") else "tab:red"
            for p, alpha in zip(paths, alphas):
                p = np.concatenate([start[None], p])  # draw from the current position
                ax.plot(p[:, 0], p[:, 1], color=color, alpha=float(alpha), lw=1.2, zorder=2)
            truth = np.concatenate([start[None], gt[i]])
            ax.plot(truth[:, 0], truth[:, 1], "k--", lw=1.6, label="ground truth", zorder=3)
            ax.plot(*start, "ko", ms=4, zorder=4)
            ax.set_xlim(centre[0] - half, centre[0] + half)
            ax.set_ylim(centre[1] - half, centre[1] + half)
            ax.set_aspect("equal")
            ax.set_title(f"{title}\n{tokens[i][:32]}", fontsize=8)
            ax.tick_params(labelsize=6)
    axes[0][0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure2(
    path: Path, rows: list[dict], methods: list[str], ks: list[int], base_label: str
) -> None:
    """Change in minADE_k / minFDE_k vs the number of proposals; one panel per method."""
    fig, axes = plt.subplots(1, len(methods), figsize=(5.5 * len(methods), 4), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, method in zip(axes[0], methods):
        for index, k in enumerate(ks):
            sweep = sorted(
                (
                    r
                    for r in rows
                    if r["method"] == method and r["k"] == k and "members_per_family" in r
                ),
                key=lambda r: r["proposals"],
            )
            x = [r["proposals"] for r in sweep]
            color = colors[index % len(colors)]
            ax.plot(x, [r["delta_minADE"] for r in sweep], "-o", color=color, label=f"minADE_{k}")
            ax.plot(x, [r["delta_minFDE"] for r in sweep], "--s", color=color, label=f"minFDE_{k}")
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.set_title(METHOD_TITLES.get(method, method))
        ax.set_xlabel("number of proposals")
        ax.set_ylabel("change in error (m)")
        ax.text(0.01, 0.01, f"relative to {base_label}", transform=ax.transAxes, fontsize=7)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_map_risk(path: Path, rows: list[dict], ks: list[int]) -> None:
    """The map-aware risk's trade-off: off-road rate against minADE_k, one point per lambda."""
    fig, axes = plt.subplots(1, len(ks), figsize=(5 * len(ks), 4), squeeze=False)
    for ax, k in zip(axes[0], ks):
        sweep = sorted(
            (r for r in rows if r["k"] == k and "lambda" in r), key=lambda r: r["lambda"]
        )
        ax.plot([r["minADE"] for r in sweep], [r["offroad"] for r in sweep], "-o")
        for r in sweep:
            ax.annotate(
                f"λ={r['lambda']:g}",
                (r["minADE"], r["offroad"]),
                fontsize=7,
                textcoords="offset points",
                xytext=(4, 4),
            )
        ax.set_xlabel(f"minADE_{k} (m)")
        ax.set_ylabel(f"off-road rate of the selected {k}")
        ax.set_title(f"MBRM with the map-aware risk, k = {k}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
