"""Draw a world around one prediction target: map layers, agents, history, ground truth
and oracle futures.

python -m data.synthetic.render --dataroot DIR --out PNG [--token T] [--split val] [--radius 70]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402
from nuscenes import NuScenes  # noqa: E402
from nuscenes.eval.prediction.splits import get_prediction_challenge_split  # noqa: E402
from nuscenes.map_expansion.map_api import NuScenesMap  # noqa: E402
from nuscenes.prediction import PredictHelper  # noqa: E402

from common.entry import one_line_errors  # noqa: E402
from common.errors import WorldError  # noqa: E402
from data.synthetic.stats import endpoint_groups  # noqa: E402
from data.synthetic.world import VERSION  # noqa: E402

LAYER_STYLE = {  # layer: (face colour, edge colour, z order)
    "drivable_area": ("#d9d9d9", "none", 0),
    "carpark_area": ("#c6d5e8", "#8aa4c8", 1),
    "walkway": ("#efe3c8", "none", 1),
    "ped_crossing": ("#ffffff", "#999999", 2),
    "stop_line": ("#d62728", "none", 3),
}


def _polys(m: NuScenesMap, layer: str, tokens: list[str]):
    for t in tokens:
        rec = m.get(layer, t)
        ptoks = rec["polygon_tokens"] if layer == "drivable_area" else [rec["polygon_token"]]
        for pt in ptoks:
            poly = m.extract_polygon(pt)
            yield np.asarray(poly.exterior.coords), [np.asarray(h.coords) for h in poly.interiors]


def _box(x, y, yaw, w, length):
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array(
        [[length / 2, w / 2], [length / 2, -w / 2], [-length / 2, -w / 2], [-length / 2, w / 2]]
    )
    return corners @ np.array([[c, s], [-s, c]]) + [x, y]


def pick_token(dataroot: Path, split: str, helper: PredictHelper, reach: float = 2.0) -> str:
    """A target whose oracle futures split into the most sizeable groups (a telling
    picture), among those whose ground truth ends within ``reach`` metres of an oracle
    future's endpoint: the picture then shows the futures covering what happened."""
    path = dataroot / "oracle" / f"{split}.npz"
    if path.is_file():
        z = np.load(path)
        if len(z["tokens"]):
            ends = z["futures"][:, :, -1]
            min_size = max(2, ends.shape[1] // 8)
            groups = np.array([endpoint_groups(e, 5.0, min_size) for e in ends])
            spread = np.ptp(ends, axis=1).max(-1)
            for i in np.lexsort((spread, groups))[::-1]:
                inst, sample = str(z["tokens"][i]).split("_")
                gt = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=False)
                if len(gt) and np.linalg.norm(ends[i] - gt[-1], axis=-1).min() <= reach:
                    return str(z["tokens"][i])
    tokens = get_prediction_challenge_split(split, str(dataroot))
    if not tokens:
        raise WorldError(f"{dataroot}: the {split} split has no targets to draw")
    return tokens[0]


def render(
    dataroot: str | Path,
    out: str | Path,
    token: str | None = None,
    split: str = "val",
    radius: float = 70.0,
) -> Path:
    root = Path(dataroot)
    if not (root / VERSION / "scene.json").is_file():
        raise WorldError(
            f"{root}: no {VERSION}/scene.json; generate a world first (python -m data.synthetic)"
        )
    if token is not None and token.count("_") != 1:
        raise WorldError(f"bad token {token!r}: expected <instance>_<sample>")
    nusc = NuScenes(VERSION, dataroot=str(root), verbose=False)
    helper = PredictHelper(nusc)
    token = token or pick_token(root, split, helper)
    inst, sample = token.split("_")
    try:
        ann = helper.get_sample_annotation(inst, sample)
    except KeyError:
        raise WorldError(f"token {token} is not an annotation of {root}") from None
    m = NuScenesMap(str(root), helper.get_map_name_from_sample_token(sample))
    x, y = ann["translation"][:2]
    box = (x - radius, y - radius, x + radius, y + radius)

    fig, ax = plt.subplots(figsize=(9, 9))
    recs = m.get_records_in_patch(
        box, list(LAYER_STYLE) + ["lane", "lane_connector"], mode="intersect"
    )
    for layer, (face, edge, z) in LAYER_STYLE.items():
        for ext, holes in _polys(m, layer, recs[layer]):
            ax.add_patch(
                PolygonPatch(ext, closed=True, facecolor=face, edgecolor=edge, lw=0.6, zorder=z)
            )
            for h in holes:
                ax.add_patch(
                    PolygonPatch(h, closed=True, facecolor="white", edgecolor="none", zorder=z)
                )
    lanes = m.discretize_lanes(recs["lane"], 1.0)
    for pts in lanes.values():
        p = np.asarray(pts)
        ax.plot(p[:, 0], p[:, 1], color="#7f7f7f", lw=0.8, zorder=4)
        ax.annotate(
            "",
            p[-1, :2],
            p[-3, :2],
            arrowprops={"arrowstyle": "->", "color": "#7f7f7f", "lw": 0.8},
            zorder=4,
        )
    for pts in m.discretize_lanes(recs["lane_connector"], 1.0).values():
        p = np.asarray(pts)
        ax.plot(p[:, 0], p[:, 1], color="#b0b0b0", lw=0.6, ls="--", zorder=4)

    for a in helper.get_annotations_for_sample(sample):
        ax_, ay_ = a["translation"][:2]
        if abs(ax_ - x) > radius or abs(ay_ - y) > radius:
            continue
        yaw = 2 * np.arctan2(a["rotation"][3], a["rotation"][0])
        w, length = a["size"][0], a["size"][1]
        cat = a["category_name"]
        is_target = a["instance_token"] == inst
        color = "#d62728" if is_target else ("#2ca02c" if cat.startswith("human") else "#1f77b4")
        ax.add_patch(
            PolygonPatch(
                _box(ax_, ay_, yaw, w, length), closed=True, facecolor=color, alpha=0.8, zorder=6
            )
        )

    oracle = root / "oracle" / f"{split}.npz"
    if oracle.is_file():
        z = np.load(oracle)
        hit = np.flatnonzero(z["tokens"] == token)
        if len(hit):
            fut = z["futures"][hit[0]]
            for f in fut:
                ax.plot(f[:, 0], f[:, 1], color="#ff7f0e", lw=0.9, alpha=0.4, zorder=7)
            ax.scatter(fut[:, -1, 0], fut[:, -1, 1], s=10, color="#ff7f0e", zorder=7)
            ax.plot([], [], color="#ff7f0e", label=f"oracle futures ({len(fut)})")
    past = helper.get_past_for_agent(inst, sample, 2, in_agent_frame=False)
    future = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=False)
    hist = np.vstack([[x, y], past]) if len(past) else np.array([[x, y]])
    ax.plot(hist[:, 0], hist[:, 1], "k.-", lw=1.5, zorder=8, label="history (2 s)")
    ax.plot(
        future[:, 0],
        future[:, 1],
        "o-",
        color="#9467bd",
        ms=3,
        lw=1.5,
        zorder=8,
        label="ground truth (6 s)",
    )
    ax.set_xlim(box[0], box[2])
    ax.set_ylim(box[1], box[3])
    ax.set_aspect("equal")
    ax.grid(False)
    ax.legend(loc="upper right")
    ax.set_title(
        f"{m.map_name}: target {token[:8]}...  (blue vehicles, green pedestrians, red target)"
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(out)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataroot", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument(
        "--token",
        default=None,
        help="<instance>_<sample>; default: the most multi-modal val target whose ground "
        "truth ends within 2 m of an oracle future",
    )
    parser.add_argument("--split", default="val", choices=["train", "train_val", "val"])
    parser.add_argument("--radius", type=float, default=70.0)
    args = parser.parse_args(argv)
    with one_line_errors("data.synthetic.render"):
        path = render(args.dataroot, args.out, args.token, args.split, args.radius)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
