"""Train one ensemble member and write its proposals.

    python train.py model=pgp seed=3                       # one member
    python train.py model=lapred variant=dropout seed=0    # an MC-dropout variant
    python train.py -m model=lapred,laformer,pgp seed=0,1,2,3   # the 12 members of 4x_mixed

A member lives at the fixed path ``<paths.root>/members/<model>/<variant>/seed=<s>/``:
``checkpoints/{best,last}.ckpt``, ``tb/`` (TensorBoard), ``proposals/<split>.npz`` and
``member.yaml``, written last, which marks the member complete. A complete member is
skipped unless ``force=true``; an interrupted one resumes from ``last.ckpt``. A run holds
the member's lock (``.lock``, common.locks) from its first look at the folder until it is
complete: a second run of the same member exits 2 with one line naming the holder.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from common.entry import program
from common.errors import SettingError, UsageError
from common.locks import LOCK_FILE, FolderLock
from common.scale import SCALES, chosen_scale
from common.settings import PathsConfig, build, check_settings, setting, typed
from data.cache.format import sha256_file
from data.config import DataConfig
from data.devkit import SPLITS

MEMBER_FILE = "member.yaml"


# -- the config schema (configs/train.yaml and its groups) --------------------------------
@dataclass
class VariantConfig:
    """configs/variant/*.yaml: how a member is trained and sampled."""

    name: str = MISSING
    dropout: float = setting(0.0, ge=0, lt=1)
    passes: int = setting(1, ge=1)  # MC-dropout passes at prediction


@dataclass
class TrainerConfig:
    """configs/trainer/*.yaml: Lightning Trainer arguments (max_epochs is the model's)."""

    accelerator: str = "cpu"
    devices: Any = 1  # a count, -1 (all), "auto" or a list of device ids
    num_nodes: int = setting(1, ge=1)
    strategy: str = "auto"
    precision: str = "32-true"
    deterministic: Any = True  # true, false or "warn"
    gradient_clip_val: float | None = setting(1.0, ge=0)
    log_every_n_steps: int = setting(10, ge=1)
    enable_progress_bar: bool = True
    check_val_every_n_epoch: int = setting(1, ge=1)  # validate (and pick best.ckpt) every N
    limit_val_batches: float = setting(1.0, ge=0)  # <= 1: a share of train_val; > 1: batches
    num_sanity_val_steps: int = setting(2, ge=-1)  # validation batches before the first epoch


@dataclass
class ModelConfig:
    """What train.py needs of configs/model/*.yaml (a family may add its own keys)."""

    name: str = MISSING
    max_epochs: int = setting(MISSING, ge=1)
    batch_size: int = setting(64, ge=1)
    scale: str = setting("demo", choices=SCALES)
    module: dict[str, Any] = MISSING


@dataclass
class ModuleConfig:
    """The options every member family shares (``models.base.MemberModule``); None: absent."""

    num_modes: int | None = setting(None, ge=1)
    lr: float | None = setting(None, gt=0)
    weight_decay: float | None = setting(None, ge=0)
    hidden: int | None = setting(None, ge=1)


@dataclass
class TrainConfig:
    """configs/train.yaml."""

    seed: int = setting(
        MISSING, ge=0, help="one seed makes one member, e.g. python train.py model=pgp seed=3"
    )
    data: DataConfig = MISSING
    model: Any = MISSING  # checked as ModelConfig / ModuleConfig: families add their own keys
    variant: VariantConfig = MISSING
    trainer: TrainerConfig = MISSING
    force: bool = False
    threads: int | None = setting(1, ge=1)
    predict_splits: list[str] = setting(["val", "train_val"], choices=SPLITS, each=True)
    monitor: str = "val/minADE_5"
    extra_callbacks: list[Any] = field(default_factory=list)
    paths: PathsConfig = field(default_factory=PathsConfig)
    member_dir: str = MISSING


ConfigStore.instance().store(name="train_schema", node=TrainConfig)


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            timeout=10,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def member_is_complete(member_dir: Path, splits: list[str]) -> bool:
    if not (member_dir / MEMBER_FILE).exists():
        return False
    return all((member_dir / "proposals" / f"{split}.npz").exists() for split in splits)


def _flatten(tree, prefix: str = "") -> dict:
    if not isinstance(tree, dict):
        return {prefix: tree}
    out = {}
    for key, value in tree.items():
        out.update(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def config_changes(member_dir: Path, cfg: DictConfig) -> list[str]:
    """Keys of the model and variant configs that differ from those a complete member
    was trained with (its member.yaml): such a member is stale, not complete."""
    try:
        stored = yaml.safe_load((member_dir / MEMBER_FILE).read_text()).get("config", {})
    except (OSError, yaml.YAMLError, AttributeError):
        return ["member.yaml (unreadable)"]
    changes = []
    for section in ("model", "variant"):
        now = _flatten(OmegaConf.to_container(cfg[section], resolve=True), section)
        then = _flatten(stored.get(section, {}), section)
        changes += sorted(k for k in now.keys() | then.keys() if now.get(k) != then.get(k))
    return changes


def check_config(cfg: DictConfig) -> None:
    """Types and ranges of every setting (TrainConfig, ModelConfig, ModuleConfig), one line."""
    if "scale" in cfg.model:  # first: every ${by_scale:...} setting depends on it
        chosen_scale(cfg)
    check_settings(cfg, TrainConfig)
    decoder, epochs = cfg.model.get("decoder"), cfg.model.get("epochs")
    if isinstance(epochs, DictConfig) and decoder not in epochs:  # before ${...decoder} resolves
        raise SettingError(
            f"model.decoder={decoder!r} is not a decoder of {cfg.model.name}: use one of "
            f"{', '.join(map(str, epochs))} (xy: the family's own decoder, path: the lane-path "
            "ablation)"
        )
    # Resolved first: the model's own interpolations (max_epochs per decoder) refer to the
    # root config, which a node merged on its own no longer sees.
    model = OmegaConf.create(OmegaConf.to_container(cfg.model, resolve=True))
    typed(model, ModelConfig, "model.")
    typed(model.module, ModuleConfig, "model.module.")
    block = model.module.get(model.get("decoder") or "")
    if isinstance(block, DictConfig):  # a family's options per decoder (xy, path)
        typed(block, ModuleConfig, f"model.module.{model.decoder}.")
    if cfg.variant.name == "deterministic" and cfg.variant.passes != 1:
        raise SettingError(
            "a deterministic member predicts one pass: set variant=dropout for MC-dropout passes"
        )


def write_member_file(member_dir: Path, content: dict) -> None:
    tmp = member_dir / f".{MEMBER_FILE}.tmp"
    tmp.write_text(OmegaConf.to_yaml(OmegaConf.create(content)))
    tmp.replace(member_dir / MEMBER_FILE)


def launch_rank() -> int:
    """This process's rank when a launcher started several for one member (Lightning's DDP
    children: LOCAL_RANK, NODE_RANK; torchrun: RANK; srun: SLURM_PROCID), else 0."""
    keys = ("RANK", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK")
    return max(int(os.environ.get(key) or 0) for key in keys)


def hold_member(lock: FolderLock, label: str, member_dir: Path) -> None:
    """One writer per member folder: a second run of the member exits 2 with one line.
    Under DDP the lock is rank 0's: the other ranks write nothing outside Lightning."""
    if launch_rank() != 0:
        return
    lock.acquire(
        lambda holder: (
            f"member {label} at {member_dir} is being trained by {holder}: wait for that run "
            "to finish, or stop it and rerun this command (it resumes from last.ckpt)"
        )
    )


def finished(member_dir: Path, cfg: DictConfig, label: str) -> bool:
    """True when the member is complete (skip it); one line when it is stale."""
    complete = member_is_complete(member_dir, list(cfg.predict_splits))
    changes = config_changes(member_dir, cfg) if complete and not cfg.force else []
    if changes:
        shown = ", ".join(changes[:6]) + (" ..." if len(changes) > 6 else "")
        raise UsageError(
            f"member {label} at {member_dir} was trained with another config ({shown} "
            "differ); force=true retrains it, or choose another paths.root"
        )
    if complete and not cfg.force:
        print(
            f"train.py: member {label} is complete at {member_dir}; skipping (force=true retrains)"
        )
    return complete and not cfg.force


def clear_member(member_dir: Path) -> None:
    """force=true: everything of the old member goes, except the lock this run holds."""
    for child in member_dir.iterdir():
        if child.name == LOCK_FILE:
            continue
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()


def train_member(cfg: DictConfig) -> Path:
    check_config(cfg)
    member_dir = Path(cfg.member_dir)
    label = f"{cfg.model.name}/{cfg.variant.name}/seed={cfg.seed}"
    with FolderLock(member_dir / LOCK_FILE) as lock:  # released when the member is done
        if member_dir.is_dir():  # first: a run in progress is answered before anything else
            hold_member(lock, label, member_dir)
        if finished(member_dir, cfg, label):
            return member_dir
        return _train(cfg, member_dir, label, lock)


def _train(cfg: DictConfig, member_dir: Path, label: str, lock: FolderLock) -> Path:
    splits = list(cfg.predict_splits)
    # Lightning and torch load only now: a bad command or a complete member is answered fast.
    import lightning as L
    import torch
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    from ensemble.proposals import save_proposals
    from trainer import Throughput, build_trainer, predict_split

    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    # The model first: a bad model option (e.g. model.aggregator=nosuch) writes nothing.
    model = build(cfg.model.module, "model.module", dropout=cfg.variant.dropout)
    member_dir.mkdir(parents=True, exist_ok=True)  # an uncreatable folder fails before the work
    if not lock.held:  # a new member folder: its lock now, before any file is written
        hold_member(lock, label, member_dir)
        if finished(member_dir, cfg, label):  # another run completed it meanwhile
            return member_dir
    datamodule = build(cfg.data, "data")
    datamodule.prepare_data()

    throughput = Throughput()
    trainer, checkpoint = build_trainer(cfg, member_dir, throughput, model)
    if cfg.force and launch_rank() == 0:  # only now that everything is built: a failed
        clear_member(member_dir)  # start keeps the old member
    last = member_dir / "checkpoints" / "last.ckpt"
    resume = str(last) if last.exists() else None
    if resume:
        print(f"train.py: resuming {label} from {last}")
    start = time.perf_counter()
    try:
        trainer.fit(
            model, datamodule=datamodule, ckpt_path=resume, weights_only=True if resume else None
        )
    except MisconfigurationException as error:  # a trainer.* value that does not fit the
        # data, found once the loaders exist (e.g. limit_val_batches=0.25 of 2 batches)
        raise SettingError(
            f"bad trainer setting for this data: {' '.join(str(error).split())} (fix the "
            "trainer.* overrides)"
        ) from error
    fit_seconds = throughput.earlier_fit_seconds + time.perf_counter() - start  # + before a resume
    if not trainer.is_global_zero:  # under DDP only rank 0 writes the member
        return member_dir

    best = member_dir / "checkpoints" / "best.ckpt"
    if not best.exists() and not any(p.requires_grad for p in model.parameters()):
        # Nothing was optimised (the cv floor), so Lightning saw no step to checkpoint.
        trainer.save_checkpoint(best)
        trainer.save_checkpoint(last)
    if not best.exists():
        raise UsageError(
            f"training of {label} produced no {best}: did validation log '{cfg.monitor}'?"
        )
    model = type(model).load_from_checkpoint(str(best), map_location="cpu", weights_only=True)
    device = torch.device(
        "cuda" if cfg.trainer.accelerator == "gpu" and torch.cuda.is_available() else "cpu"
    )
    checkpoint_sha = sha256_file(best)
    for split in splits:
        tokens, traj, prob = predict_split(
            model, datamodule, split, cfg.variant.passes, cfg.seed, device
        )
        expected = datamodule.tokens(split)
        if tokens != expected:
            raise UsageError(
                f"proposals for {split} came out in another order than the split's targets"
            )
        meta = {
            "model": cfg.model.name,
            "variant": cfg.variant.name,
            "seed": cfg.seed,
            "passes": cfg.variant.passes,
            "data_hash": datamodule.cache_hash,
            "checkpoint_sha256": checkpoint_sha,
            "split": split,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        save_proposals(member_dir / "proposals" / f"{split}.npz", tokens, traj, prob, meta)

    val_metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
    write_member_file(
        member_dir,
        {
            "member": {
                "model": cfg.model.name,
                "decoder": cfg.model.get("decoder"),
                "class": f"{type(model).__module__}.{type(model).__qualname__}",
                "variant": cfg.variant.name,
                "seed": cfg.seed,
            },
            "git_commit": git_commit(),
            "data_hash": datamodule.cache_hash,
            "checkpoint_sha256": checkpoint_sha,
            "best_score": {cfg.monitor: float(checkpoint.best_model_score)}
            if checkpoint.best_model_score is not None
            else {},
            "last_val_metrics": val_metrics,
            "epochs": int(trainer.current_epoch),
            "fit_seconds": round(fit_seconds, 2),
            "train_samples_per_second": throughput.samples_per_second,
            "config": json.loads(json.dumps(OmegaConf.to_container(cfg, resolve=True))),
        },
    )
    print(f"train.py: member {label} complete at {member_dir} ({fit_seconds:.0f} s)")
    return member_dir


main = program("train.py", config_name="train")(train_member)

if __name__ == "__main__":
    main()
