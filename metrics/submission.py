"""The nuScenes prediction leaderboard's submission file: a JSON list of
``Prediction.serialize()`` dicts (instance, sample, prediction [K, T, 2] global, probabilities
[K]), at most 25 modes each."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from nuscenes.eval.prediction.data_classes import MAX_NUMBER_OF_MODES, Prediction

from common.errors import MetricsError
from metrics.devkit_eval import to_predictions


@dataclass
class Submission:
    tokens: list[str]  # [A] "<instance>_<sample>"
    traj: np.ndarray  # [A, K, T, 2] float64, global metres
    prob: np.ndarray  # [A, K] float64


def write_submission(path: str | os.PathLike, tokens: list[str], pred_global, prob) -> Path:
    """Write the leaderboard JSON for pred_global [A, K, T, 2], prob [A, K] atomically."""
    k = np.shape(prob)[-1] if np.ndim(prob) == 2 else None
    if k is not None and k > MAX_NUMBER_OF_MODES:
        raise MetricsError(
            f"{path}: {k} modes per agent; the leaderboard takes at most {MAX_NUMBER_OF_MODES}"
        )
    entries = [p.serialize() for p in to_predictions(tokens, pred_global, prob)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(entries, f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_submission(path: str | os.PathLike) -> Submission:
    """Read a leaderboard JSON (every entry checked by the devkit's ``Prediction``)."""
    path = Path(path)
    try:
        entries = json.loads(path.read_text())
    except FileNotFoundError:
        raise MetricsError(f"{path}: no such submission file") from None
    except json.JSONDecodeError as error:
        raise MetricsError(f"{path}: not valid JSON ({error}); rewrite it") from None
    if not isinstance(entries, list) or not entries:
        raise MetricsError(f"{path}: a submission is a non-empty JSON list of predictions")
    tokens, trajs, probs = [], [], []
    for i, entry in enumerate(entries):
        try:
            prediction = Prediction.deserialize(entry)
        except (KeyError, TypeError, ValueError) as error:
            raise MetricsError(f"{path}: entry {i}: {str(error).splitlines()[0]}") from None
        tokens.append(f"{prediction.instance}_{prediction.sample}")
        trajs.append(prediction.prediction)
        probs.append(prediction.probabilities)
    shapes = {t.shape for t in trajs}
    if len(shapes) > 1:
        raise MetricsError(f"{path}: entries have differing shapes {sorted(shapes)}; pad them")
    return Submission(tokens, np.stack(trajs).astype(np.float64), np.stack(probs).astype(float))
