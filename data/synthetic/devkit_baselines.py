"""The devkit's physics baselines and official metrics on a dataroot's prediction split.

python -m data.synthetic.devkit_baselines --dataroot DIR [--split val]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from nuscenes import NuScenes
from nuscenes.eval.prediction.compute_metrics import compute_metrics
from nuscenes.eval.prediction.config import load_prediction_config
from nuscenes.eval.prediction.data_classes import Prediction
from nuscenes.eval.prediction.splits import get_prediction_challenge_split
from nuscenes.prediction import PredictHelper
from nuscenes.prediction.models.physics import ConstantVelocityHeading, PhysicsOracle

from common.errors import WorldError
from data.synthetic.world import VERSION

CONFIG = "predict_2020_icra.json"
SHORT = {"MinADEK": "minADE", "MinFDEK": "minFDE", "MissRateTopK_2": "MR"}


def _flatten(metrics: dict, ks: list[int]) -> dict[str, float]:
    out = {}
    for name, aggs in metrics.items():
        values = aggs["RowMean"]
        if name == "OffRoadRate":
            out["OffRoadRate"] = float(values[0])
        else:
            for k, v in zip(ks, values):
                out[f"{SHORT.get(name, name)}_{k}"] = float(v)
    return out


def split_tokens(root: Path, split: str) -> list[str]:
    """The prediction split's '<instance>_<sample>' tokens of a dataroot, read by the devkit;
    one line when the dataroot is no world or the split is unknown or empty."""
    if not (root / VERSION / "scene.json").is_file():
        raise WorldError(
            f"{root}: no {VERSION}/scene.json; generate a world with python -m data.synthetic --out {root}"
        )
    try:
        tokens = get_prediction_challenge_split(split, str(root))
    except ValueError as e:
        raise WorldError(f"bad split {split!r}: {e}") from None
    if not tokens:
        raise WorldError(f"{root}: the {split} split has no prediction targets")
    return tokens


def baseline_metrics(dataroot: str | Path, split: str = "val") -> dict[str, dict[str, float]]:
    """{"ConstantVelocityHeading": {...}, "PhysicsOracle": {...}, "GroundTruth": {...}}."""
    root = Path(dataroot)
    tokens = split_tokens(root, split)
    nusc = NuScenes(VERSION, dataroot=str(root), verbose=False)
    helper = PredictHelper(nusc)
    config = load_prediction_config(helper, CONFIG)
    ks = next(m.k_to_report for m in config.metrics if hasattr(m, "k_to_report"))
    results = {}
    for model_cls in (ConstantVelocityHeading, PhysicsOracle):
        model = model_cls(config.seconds, helper)
        preds = [model(t).serialize() for t in tokens]
        results[model_cls.__name__] = _flatten(compute_metrics(preds, helper, config), ks)
    gt = []
    for t in tokens:
        inst, sample = t.split("_")
        future = helper.get_future_for_agent(inst, sample, config.seconds, in_agent_frame=False)
        gt.append(Prediction(inst, sample, future[None], np.ones(1)).serialize())
    results["GroundTruth"] = _flatten(compute_metrics(gt, helper, config), ks)
    results["targets"] = {"count": float(len(tokens))}
    return results


def format_table(results: dict[str, dict[str, float]]) -> str:
    cols = ["minADE_1", "minADE_5", "minADE_10", "minFDE_1", "MR_1", "MR_5", "MR_10", "OffRoadRate"]
    lines = [f"{'model':<24}" + "".join(f"{c:>12}" for c in cols)]
    for name, row in results.items():
        if name == "targets":
            continue
        lines.append(f"{name:<24}" + "".join(f"{row.get(c, float('nan')):>12.3f}" for c in cols))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataroot", required=True)
    parser.add_argument("--split", default="val", choices=["train", "train_val", "val"])
    args = parser.parse_args(argv)
    try:
        results = baseline_metrics(args.dataroot, args.split)
    except WorldError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{args.split}: {int(results['targets']['count'])} targets, devkit {CONFIG}")
    print(format_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
