"""Reading a prediction file in the nuScenes prediction-challenge format, checked.

The format is a JSON list of the devkit's ``Prediction.serialize()`` records::

    [{"instance": str, "sample": str,
      "prediction": [K][12][2] global x, y (metres), "probabilities": [K]}, ...]

(what ``nuscenes/eval/prediction/baseline_model_inference.py`` and predict.py write). Every
problem is one ``PredictionFileError`` line naming the file, the record and its token, the
field and the fix; nothing is written. Records may hold different numbers of modes: shorter
ones are padded with copies of their own first mode at probability 0, so the padding never
changes a minimum over modes and pools as zero weight (the samplers' padding).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import MissingMemberError, PredictionFileError

HORIZON = 12  # steps: 6 s at 2 Hz, the challenge's horizon
MAX_MODES = 25  # the devkit's MAX_NUMBER_OF_MODES
PROB_SUM_TOLERANCE = 1e-3
FIELDS = ("instance", "sample", "prediction", "probabilities")
FORMAT = (
    "a JSON list of {instance, sample, prediction [K][12][2] global, probabilities [K]} "
    "records (the devkit's Prediction.serialize())"
)


@dataclass
class PredictionFile:
    """One file's predictions, in the file's record order."""

    path: Path
    tokens: list[str]  # [A] "<instance>_<sample>"
    traj: np.ndarray  # [A, K, T, 2] float64, as written (global metres)
    prob: np.ndarray  # [A, K] float64; padded modes have probability 0
    modes: np.ndarray  # [A] int: each record's own number of modes
    sha256: str

    @property
    def max_modes(self) -> int:
        return int(self.traj.shape[1])


def read_prediction_file(path: str | Path) -> PredictionFile:
    """Parse and check one file (format, shapes, values; tokens against a split: elsewhere)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingMemberError(
            f"prediction file {path} is missing: fix the path (an ensemble config's relative "
            "path is read under paths.root)"
        ) from None
    except IsADirectoryError:
        raise PredictionFileError(f"{path} is a folder, not a prediction file") from None
    try:
        records = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        detail = (
            f"line {error.lineno} column {error.colno}: {error.msg}"
            if isinstance(error, json.JSONDecodeError)
            else _first_line(error)
        )
        raise PredictionFileError(
            f"{path} is not JSON ({detail}); a prediction file is {FORMAT}"
        ) from None
    if not isinstance(records, list):
        raise PredictionFileError(
            f"{path} holds a JSON {type(records).__name__}, not a list; a prediction file is "
            f"{FORMAT}"
        )
    if not records:
        raise PredictionFileError(f"{path} is an empty list; a prediction file is {FORMAT}")
    tokens, trajs, probs = [], [], []
    for index, record in enumerate(records):
        token, traj, prob = _record(path, index, record)
        tokens.append(token)
        trajs.append(traj)
        probs.append(prob)
    modes = np.array([len(p) for p in probs])
    width = int(modes.max())
    traj = np.empty((len(trajs), width, HORIZON, 2))
    prob = np.zeros((len(trajs), width))
    for i, (t, p) in enumerate(zip(trajs, probs)):
        traj[i, : len(p)], traj[i, len(p) :] = t, t[0]
        prob[i, : len(p)] = p
    return PredictionFile(path, tokens, traj, prob, modes, hashlib.sha256(data).hexdigest())


def _first_line(error: Exception) -> str:
    return str(error).splitlines()[0] if str(error) else type(error).__name__


def _numbers(path: Path, where: str, name: str, value, shape: str) -> np.ndarray:
    """``value`` as a float64 array of numbers (not strings, booleans or ragged lists)."""
    try:
        array = np.asarray(value)
    except ValueError:  # ragged nesting
        array = None
    if array is None or array.dtype.kind not in "iuf" or array.size == 0:
        raise PredictionFileError(
            f"{path}: {where}: {name} is not a {shape} list of numbers; a prediction file is "
            f"{FORMAT}"
        )
    return array.astype(np.float64)


def _record(path: Path, index: int, record) -> tuple[str, np.ndarray, np.ndarray]:
    if not isinstance(record, dict):
        raise PredictionFileError(
            f"{path}: record {index} is a JSON {type(record).__name__}, not an object; a "
            f"prediction file is {FORMAT}"
        )
    missing = [field for field in FIELDS if field not in record]
    if missing:
        raise PredictionFileError(
            f"{path}: record {index} lacks {', '.join(map(repr, missing))}; a prediction file "
            f"is {FORMAT}"
        )
    instance, sample = record["instance"], record["sample"]
    if not (isinstance(instance, str) and isinstance(sample, str) and instance and sample):
        raise PredictionFileError(
            f"{path}: record {index}: instance and sample must be non-empty token strings"
        )
    if "_" in instance or "_" in sample:
        raise PredictionFileError(
            f"{path}: record {index}: tokens hold no '_' (the split's tokens are "
            f"'<instance>_<sample>'); got instance {instance!r}, sample {sample!r}"
        )
    token = f"{instance}_{sample}"
    where = f"record {index} ({token})"
    traj = _numbers(path, where, "prediction", record["prediction"], "[K][12][2]")
    prob = _numbers(path, where, "probabilities", record["probabilities"], "[K]")
    if traj.ndim != 3 or traj.shape[2] != 2:
        raise PredictionFileError(
            f"{path}: {where}: prediction has shape {list(traj.shape)}, expected [K][12][2] "
            "(modes, steps, x y)"
        )
    modes, steps = traj.shape[:2]
    if steps != HORIZON:
        raise PredictionFileError(
            f"{path}: {where}: a horizon of {steps} steps; the challenge's is {HORIZON} "
            "(6 s at 2 Hz): predict 12 future positions per mode"
        )
    if modes > MAX_MODES:
        raise PredictionFileError(
            f"{path}: {where}: {modes} modes; the devkit takes at most {MAX_MODES}: keep the "
            f"{MAX_MODES} most probable"
        )
    if prob.shape != (modes,):
        raise PredictionFileError(
            f"{path}: {where}: probabilities has shape {list(prob.shape)} for {modes} modes; "
            "give one probability per mode"
        )
    if not (np.isfinite(traj).all() and np.isfinite(prob).all()):
        field = "prediction" if not np.isfinite(traj).all() else "probabilities"
        raise PredictionFileError(
            f"{path}: {where}: {field} holds NaN or inf; write finite values only"
        )
    if (prob < 0).any():
        raise PredictionFileError(
            f"{path}: {where}: negative probability {float(prob.min()):g}; probabilities "
            "must be >= 0"
        )
    if abs(prob.sum() - 1.0) > PROB_SUM_TOLERANCE:
        raise PredictionFileError(
            f"{path}: {where}: probabilities sum to {prob.sum():.6g}, not 1 (tolerance "
            f"{PROB_SUM_TOLERANCE}); normalise each record's probabilities"
        )
    return token, traj, prob
