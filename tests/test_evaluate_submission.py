"""submission=true on a tiny synthetic dataroot: the devkit's compute_metrics on the written
submission.json gives the numbers of our table's submission rows."""

import json

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

import evaluate
from tests.fixtures.ensemble import FakeTargets, fabricate_world


def _targets_from_dataroot(dataroot) -> FakeTargets:
    from nuscenes import NuScenes
    from nuscenes.eval.common.utils import quaternion_yaw
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.prediction import PredictHelper
    from pyquaternion import Quaternion

    helper = PredictHelper(NuScenes("v1.0-trainval", dataroot=str(dataroot), verbose=False))
    tokens, gt, pose, map_name = [], [], [], []
    for token in get_prediction_challenge_split("val", dataroot=str(dataroot)):
        instance, sample = token.split("_")
        future = helper.get_future_for_agent(instance, sample, 6, in_agent_frame=False)
        if future.shape != (12, 2):
            continue
        annotation = helper.get_sample_annotation(instance, sample)
        yaw = quaternion_yaw(Quaternion(annotation["rotation"]))
        tokens.append(token)
        gt.append(future)
        pose.append([*annotation["translation"][:2], yaw])
        map_name.append(helper.get_map_name_from_sample_token(sample))
    gt = np.asarray(gt, dtype=np.float32)
    pose = np.asarray(pose, dtype=np.float64)
    speed = np.maximum(np.linalg.norm(gt[:, 0] - pose[:, :2], axis=1) / 0.5, 1.0)
    return FakeTargets(tokens, gt, pose, map_name, None, speed)


def _run_with_submission(tiny_world, root, offroad: bool):
    targets = _targets_from_dataroot(tiny_world)
    assert len(targets.tokens) >= 5
    fabricate_world(
        root,
        seeds=1,
        splits=("val",),
        dataroot=str(tiny_world),
        targets_by_split={"val": targets},
    )
    with initialize_config_dir(str(evaluate.CONFIG_DIR), version_base="1.3"):
        cfg = compose(
            "evaluate",
            overrides=[
                f"paths.root={root}",
                "ensemble=1x_mixed",
                "samplers=[topk]",
                "nms_threshold=2.0",
                "member_weights.fit=false",
                "submission=true",
                "figure1.enabled=false",
                f"offroad={str(offroad).lower()}",
            ],
        )
    final = evaluate.run(cfg)
    predictions = json.loads((final / "submission.json").read_text())
    assert [f"{p['instance']}_{p['sample']}" for p in predictions] == targets.tokens
    assert all(len(p["probabilities"]) == 10 for p in predictions)
    rows = json.loads((final / "results.json").read_text())["rows"]
    ours = {r["k"]: r for r in rows if "submission" in r["method"]}
    assert sorted(ours) == [1, 5, 10]
    return predictions, ours


def _devkit(dataroot, predictions, config=None):
    from nuscenes import NuScenes
    from nuscenes.eval.prediction.compute_metrics import compute_metrics
    from nuscenes.eval.prediction.config import load_prediction_config
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(NuScenes("v1.0-trainval", dataroot=str(dataroot), verbose=False))
    if config is None:  # the leaderboard's own config (loads every map's drivable mask: slow)
        config = load_prediction_config(helper, "predict_2020_icra.json")
    return compute_metrics(predictions, helper, config)


def _check_displacement(ours, devkit):
    for index, k in enumerate((1, 5, 10)):
        assert ours[k]["minADE"] == pytest.approx(devkit["MinADEK"]["RowMean"][index], abs=1e-4)
        assert ours[k]["minFDE"] == pytest.approx(devkit["MinFDEK"]["RowMean"][index], abs=1e-4)
        assert ours[k]["MR"] == pytest.approx(devkit["MissRateTopK_2"]["RowMean"][index], abs=1e-6)


def test_submission_displacement_metrics_match_the_devkit(tiny_world, tmp_path):
    """The devkit's compute_metrics with the leaderboard's displacement metrics."""
    from nuscenes.eval.prediction.config import PredictionConfig
    from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, MissRateTopK, RowMean

    predictions, ours = _run_with_submission(tiny_world, tmp_path, offroad=False)
    ks = [1, 5, 10]
    config = PredictionConfig(
        [MinFDEK(ks, [RowMean()]), MinADEK(ks, [RowMean()]), MissRateTopK(ks, [RowMean()], 2)],
        seconds=6,
    )
    _check_displacement(ours, _devkit(tiny_world, predictions, config))


@pytest.mark.slow
def test_submission_matches_the_devkit_leaderboard_config(tiny_world, tmp_path):
    """All four leaderboard metrics, off-road included (the devkit rasterises 4 maps: slow)."""
    predictions, ours = _run_with_submission(tiny_world, tmp_path, offroad=True)
    devkit = _devkit(tiny_world, predictions)
    _check_displacement(ours, devkit)
    for k in (1, 5, 10):  # one off-road value per submitted list, over all its modes
        assert ours[k]["offroad"] == pytest.approx(devkit["OffRoadRate"]["RowMean"][0], abs=1e-6)
