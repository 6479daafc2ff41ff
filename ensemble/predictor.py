"""The ensemble as one model: member checkpoints in, k trajectories per agent out, in memory.

    predictor = EnsemblePredictor.from_ensemble("4x_mixed", root="artifacts", sampler="mbrm", k=10)
    out = predictor(batch)                       # a SceneBatch -> EnsembleOutput (global frame)
    out = predictor.predict_scene(dataroot, instance_token, sample_token)

Its selections equal evaluate.py's on the members' proposal files (same sampler, same seed,
the same batches): both run ``ensemble.inference.member_proposals`` and ``ensemble.pool``.
Prediction-file members of the ensemble config (``{submission, name, weight}``,
ensemble.submissions) pool in after the trained ones, looked up by token, as evaluate.py
pools them.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import get_class, instantiate
from torch import nn

from common.config_groups import group_config
from common.errors import EnsembleError, MemberMismatchError, PredictionFileError
from data.batch import SceneBatch
from ensemble.checkpoints import MemberCheckpoint, read_member
from ensemble.inference import member_proposals
from ensemble.members import MemberSpec
from ensemble.pool import PooledSet, check_member_weights, pool_tensors
from ensemble.prediction_files import PredictionFile, read_prediction_file
from ensemble.submissions import (
    SubmissionSpec,
    check_first_steps,
    check_global_coordinates,
    check_split_tokens,
    entry_weights,
    first_steps,
    kept_tokens,
    resolve_ensemble,
)
from sampling import Selection


@dataclass
class EnsembleOutput:
    """One batch's forecast: ``selection`` (traj [B, k, T, 2] global, prob [B, k] descending),
    the pooled proposals (global) when asked for, and the time of each stage in ms."""

    tokens: list[str]
    selection: Selection
    pooled: PooledSet | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)


def sampler_entry(sampler: str | Mapping) -> dict:
    """A sampler config: the name of ``configs/sampler/<name>.yaml``, or such a dict."""
    return group_config("sampler", sampler) if isinstance(sampler, str) else dict(sampler)


class EnsemblePredictor(L.LightningModule):
    """Members (checkpoints of train.py) pooled into q(y) and a sampler's k of it.

    Hyperparameters are plain: member folders, the sampler's config dict, k, member weights,
    the sampler seed and the expected data hash, so the predictor itself can be checkpointed.
    Members load on first use, onto the predictor's device; the sampler runs there too.
    """

    def __init__(
        self,
        members: Sequence[str],
        sampler: Mapping[str, Any],
        k: int,
        member_weights: Sequence[float] | None = None,
        seed: int = 0,
        data_hash: str | None = None,
        return_pooled: bool = False,
        files: Sequence[Mapping[str, Any]] = (),
    ):
        """``members``: member folders; ``files``: prediction files ``{path, name}`` pooled
        after them; ``member_weights``: one per member, then one per file."""
        super().__init__()
        self.save_hyperparameters()
        if not members and not files:
            raise EnsembleError("EnsemblePredictor: no members; name at least one member folder")
        self.records: list[MemberCheckpoint] = [read_member(m) for m in members]
        if self.records:
            self._check_records(data_hash)
        self.files: list[PredictionFile] = [read_prediction_file(f["path"]) for f in files]
        self._file_rows = [{t: i for i, t in enumerate(f.tokens)} for f in self.files]
        for file in self.files:
            check_split_tokens(file, file.tokens, "its own")  # a token twice
        if member_weights is not None:
            check_member_weights(member_weights, len(self.records) + len(self.files))
        total = sum(r.proposals or 0 for r in self.records) + sum(f.max_modes for f in self.files)
        if k < 1:
            raise EnsembleError(f"k = {k}: k must be at least 1")
        if all(r.proposals is not None for r in self.records) and k > total:
            raise EnsembleError(
                f"k = {k} is larger than the {total} pooled proposals of these "
                f"{len(self.records) + len(self.files)} members; lower k or add members"
            )
        entry = dict(sampler)
        if "seed" in entry:
            entry["seed"] = seed
        self.sampler = instantiate(entry)  # a plain callable, not a module
        self.members = nn.ModuleList()  # filled by load_members()
        self._readers: dict[tuple[str, str], Any] = {}

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_ensemble(
        cls,
        ensemble: str | Mapping,
        root: str | Path,
        sampler: str | Mapping,
        k: int,
        split: str = "val",
        **options: Any,
    ) -> EnsemblePredictor:
        """From ``configs/ensemble/<name>.yaml`` (or such a dict) and the members under ``root``;
        a prediction file's ``{split}`` is ``split``. Without ``member_weights`` each file
        weighs its entry's ``weight`` against a trained member's 1."""
        cfg = group_config("ensemble", ensemble) if isinstance(ensemble, str) else dict(ensemble)
        specs = resolve_ensemble(cfg, root)
        trained = [s for s in specs if isinstance(s, MemberSpec)]
        folders = [str(spec.directory(root)) for spec in trained]
        for spec, folder in zip(trained, folders):
            read_member(folder, spec)  # a missing member names its train.py command
        files = [
            {"path": str(s.file(split)), "name": s.name}
            for s in specs
            if isinstance(s, SubmissionSpec)
        ]
        if files and options.get("member_weights") is None:
            options["member_weights"] = entry_weights(specs).tolist()
        return cls(folders, sampler_entry(sampler), k, files=files, **options)

    @classmethod
    def from_folders(
        cls, folders: Sequence[str | Path], sampler: str | Mapping, k: int, **options: Any
    ) -> EnsemblePredictor:
        return cls([str(f) for f in folders], sampler_entry(sampler), k, **options)

    def _check_records(self, data_hash: str | None) -> None:
        first = self.records[0]
        for record in self.records:
            expected = data_hash if data_hash is not None else first.data_hash
            if record.data_hash != expected:
                against = "the data" if data_hash is not None else f"member {first.spec}"
                raise MemberMismatchError(
                    f"member {record.spec} was trained on data cache {record.data_hash}, but "
                    f"{against} has {expected}: retrain it on this data "
                    f"(`{record.spec.train_command()} force=true`) or point data at its dataroot"
                )

    def check_files(self, tokens: Sequence[str], origin, split: str) -> None:
        """Every prediction file against a split (its tokens in order, the agents' current
        positions ``origin [A, 2]``): each token once, all of the split's and no other,
        global coordinates; one PredictionFileError line otherwise (as evaluate.py checks)."""
        for file in self.files:
            check_split_tokens(file, tokens, split)
            check_global_coordinates(file, origin, tokens)
        if self.files:
            kept_tokens(self.files, tokens, split, "error")

    def file_proposals(self, batch: SceneBatch) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Each prediction file's modes for the batch's tokens: traj [B, 1, K, T, 2] (global)
        and prob [B, 1, K], float32 on the predictor's device."""
        trajs, probs = [], []
        origin = batch.pose[:, :2].double().cpu().numpy()
        for file, where in zip(self.files, self._file_rows):
            absent = [t for t in batch.tokens if t not in where]
            if absent:
                raise PredictionFileError(
                    f"{file.path}: no forecast for target {absent[0]!r} (and "
                    f"{len(absent) - 1} more of this batch); predict every target you forecast "
                    "(the file for the split predict.py forecasts), or leave the file out"
                )
            rows = [where[t] for t in batch.tokens]
            traj, prob = file.traj[rows], file.prob[rows]
            check_first_steps(file.path, first_steps(traj, prob), origin)
            trajs.append(torch.from_numpy(traj).float()[:, None].to(self.device))
            probs.append(torch.from_numpy(prob).float()[:, None].to(self.device))
        return trajs, probs

    @property
    def specs(self) -> list[MemberSpec]:
        return [r.spec for r in self.records]

    @property
    def data_hash(self) -> str | None:
        return self.records[0].data_hash if self.records else None

    def load_members(self) -> None:
        """Load every member's best checkpoint (weights only) onto this module's device."""
        if len(self.members) == len(self.records):
            return
        with torch.inference_mode(False):  # trainer.predict runs in inference mode
            for record in self.records[len(self.members) :]:
                model = get_class(record.target).load_from_checkpoint(
                    str(record.checkpoint), map_location=self.device, weights_only=True
                )
                self.members.append(model.eval().requires_grad_(False))

    def setup(self, stage: str) -> None:
        self.load_members()

    # -- prediction -----------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, batch: SceneBatch) -> EnsembleOutput:
        self.load_members()
        batch = batch.to(self.device)
        clock = _Clock(self.device)
        trajs, probs = [], []
        for record, model in zip(self.records, self.members):
            traj, prob = member_proposals(model, batch, record.passes, record.spec.seed)
            trajs.append(traj)
            probs.append(prob)
        file_trajs, file_probs = self.file_proposals(batch)
        trajs, probs = trajs + file_trajs, probs + file_probs
        clock.lap("members")
        pooled = pool_tensors(list(batch.tokens), trajs, probs, self.hparams.member_weights)
        pooled.require_k(self.hparams.k)
        origin = batch.pose[:, :2].float()  # = the targets file's origin (float32 of float64)
        centred = pooled.shifted(origin)
        clock.lap("pool")
        torch.manual_seed(self.hparams.seed)  # as evaluate.py before every sampler call
        chosen = self.sampler(centred.traj, centred.weight, self.hparams.k)
        clock.lap("sampler")
        selection = Selection(traj=chosen.traj + origin[:, None, None, :], prob=chosen.prob)
        return EnsembleOutput(
            list(batch.tokens),
            selection,
            pooled if self.hparams.return_pooled else None,
            clock.laps,
        )

    def predict_step(self, batch: SceneBatch, batch_idx: int) -> EnsembleOutput:
        return self(batch)

    def predict_scene(
        self,
        dataroot: str | Path,
        instance_token: str,
        sample_token: str,
        version: str = "v1.0-trainval",
    ) -> EnsembleOutput:
        """The forecast of one agent at one sample of any devkit-loadable dataroot, read with
        the datamodule's feature code and the members' sample settings."""
        from data.scene_reader import SceneReader

        key = (str(Path(dataroot).resolve()), version)
        if key not in self._readers:
            self._readers[key] = SceneReader(dataroot, version, self.sample_settings())
        batch = self._readers[key].batch([f"{instance_token}_{sample_token}"])
        return self(batch)

    def sample_settings(self) -> dict:
        """The data.sample settings the members were trained with (member.yaml)."""
        import yaml

        if not self.records:  # prediction files alone: the default sample settings
            return {}
        record = yaml.safe_load((self.records[0].directory / "member.yaml").read_text())
        return dict(record["config"]["data"].get("sample") or {})


class _Clock:
    """Wall time of consecutive stages in ms (synchronising CUDA so GPU work is counted)."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        self.laps: dict[str, float] = {}
        self._last = self._now()

    def _now(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    def lap(self, name: str) -> None:
        now = self._now()
        self.laps[name] = 1000.0 * (now - self._last)
        self._last = now
