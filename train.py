"""Train one ensemble member and write its proposals.

    python train.py model=pgp seed=3                       # one member
    python train.py model=lapred variant=dropout seed=0    # an MC-dropout variant
    python train.py -m model=lapred,laformer,pgp seed=0,1,2,3   # the 12 members of 4x_mixed

A member lives at the fixed path ``<paths.root>/members/<model>/<variant>/seed=<s>/``:
``checkpoints/{best,last}.ckpt``, ``tb/`` (TensorBoard), ``proposals/<split>.npz`` and
``member.yaml``, written last, which marks the member complete. A complete member is
skipped unless ``force=true``; an interrupted one resumes from ``last.ckpt``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from datetime import UTC, datetime
from pathlib import Path

import hydra
import lightning as L
import torch
import yaml
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from cli import UsageError, exit_on_bad_arguments, one_line_errors
from data.cache import sha256_file
from data.frames import local_to_global

MEMBER_FILE = "member.yaml"


class EpochSeed(Callback):
    """Reseed every RNG at the start of each epoch from (seed, epoch).

    Shuffling, flips and dropout then depend only on the epoch, so a run
    resumed from last.ckpt reproduces the uninterrupted one exactly on CPU.
    """

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        L.seed_everything(self.seed * 100_003 + trainer.current_epoch, workers=True, verbose=False)


class Throughput(Callback):
    """Training samples per second, measured over the fitted epochs."""

    def __init__(self) -> None:
        self.samples = 0
        self.seconds = 0.0
        self._start = 0.0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._start = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.seconds += time.perf_counter() - self._start
        self.samples += batch.size

    @property
    def samples_per_second(self) -> float | None:
        return self.samples / self.seconds if self.seconds > 0 else None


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
    if OmegaConf.is_missing(cfg, "seed"):
        raise UsageError(
            "seed is required: one seed makes one member, e.g. python train.py model=pgp seed=3"
        )
    if not isinstance(cfg.seed, int) or cfg.seed < 0:
        raise UsageError(f"seed must be a non-negative integer, got {cfg.seed!r}")
    if cfg.variant.passes < 1:
        raise UsageError(f"variant.passes must be >= 1, got {cfg.variant.passes}")
    if cfg.variant.name == "deterministic" and cfg.variant.passes != 1:
        raise UsageError(
            "a deterministic member predicts one pass: set variant=dropout for MC-dropout passes"
        )


def build_trainer(
    cfg: DictConfig, member_dir: Path, throughput: Throughput, model: L.LightningModule
) -> tuple[L.Trainer, ModelCheckpoint]:
    checkpoint = ModelCheckpoint(
        dirpath=member_dir / "checkpoints",
        filename="best",
        monitor=cfg.monitor,
        mode="min",
        save_top_k=1,
        enable_version_counter=False,
        save_on_train_epoch_end=True,  # after validation: the epoch is complete when resumed
    )
    # Every epoch's end, for resuming. Not ModelCheckpoint(save_last=True): since Lightning
    # 2.6 that writes last.ckpt only when the monitored metric improves, so a run killed
    # after its best epoch would redo every later epoch.
    latest = ModelCheckpoint(
        dirpath=member_dir / "checkpoints",
        filename="last",
        monitor=None,
        save_top_k=1,
        enable_version_counter=False,
        save_on_train_epoch_end=True,
    )
    callbacks = [checkpoint, latest, EpochSeed(cfg.seed), throughput]
    callbacks += [hydra.utils.instantiate(extra) for extra in cfg.extra_callbacks]
    trainer_args = OmegaConf.to_container(cfg.trainer, resolve=True)
    if not model.automatic_optimization:  # e.g. the cv floor: nothing to clip
        trainer_args.pop("gradient_clip_val", None)
    trainer = L.Trainer(
        **trainer_args,
        max_epochs=cfg.model.max_epochs,
        default_root_dir=str(member_dir),
        logger=TensorBoardLogger(str(member_dir), name="tb", version="", default_hp_metric=False),
        callbacks=callbacks,
    )
    return trainer, checkpoint


@torch.no_grad()
def predict_split(model, datamodule, split: str, passes: int, seed: int, device: torch.device):
    """All proposals of one split in the split's order, in global coordinates."""
    torch.manual_seed(seed)  # MC-dropout passes are reproducible too
    model.eval().to(device)
    tokens, trajs, probs = [], [], []
    for batch in tqdm(datamodule.predict_dataloader(split), desc=f"proposals {split}", leave=False):
        batch = batch.to(device)
        traj, prob = model.predict_proposals(batch, passes=passes)  # [B,P,N,T,2], [B,P,N]
        trajs.append(local_to_global(traj.double(), batch.pose.double()).float().cpu())
        probs.append(prob.float().cpu())
        tokens.extend(batch.tokens)
    return tokens, torch.cat(trajs).numpy(), torch.cat(probs).numpy()


def write_member_file(member_dir: Path, content: dict) -> None:
    tmp = member_dir / f".{MEMBER_FILE}.tmp"
    tmp.write_text(OmegaConf.to_yaml(OmegaConf.create(content)))
    tmp.replace(member_dir / MEMBER_FILE)


def train_member(cfg: DictConfig) -> Path:
    from ensemble.proposals import save_proposals

    check_config(cfg)
    member_dir = Path(cfg.member_dir)
    splits = list(cfg.predict_splits)
    label = f"{cfg.model.name}/{cfg.variant.name}/seed={cfg.seed}"
    complete = member_is_complete(member_dir, splits)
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
        return member_dir
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    # The model first: a bad model option (e.g. model.decoder=nosuch) stops before
    # anything is written.
    model = hydra.utils.instantiate(cfg.model.module, dropout=cfg.variant.dropout)
    if cfg.force and member_dir.exists():
        shutil.rmtree(member_dir)
    member_dir.mkdir(parents=True, exist_ok=True)
    datamodule = hydra.utils.instantiate(cfg.data)
    datamodule.prepare_data()

    throughput = Throughput()
    trainer, checkpoint = build_trainer(cfg, member_dir, throughput, model)
    last = member_dir / "checkpoints" / "last.ckpt"
    resume = str(last) if last.exists() else None
    if resume:
        print(f"train.py: resuming {label} from {last}")
    start = time.perf_counter()
    trainer.fit(
        model, datamodule=datamodule, ckpt_path=resume, weights_only=True if resume else None
    )
    fit_seconds = time.perf_counter() - start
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
            "seed": int(cfg.seed),
            "passes": int(cfg.variant.passes),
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
                "variant": cfg.variant.name,
                "seed": int(cfg.seed),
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


@hydra.main(config_path="configs", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> None:
    with one_line_errors("train.py"):
        train_member(cfg)


if __name__ == "__main__":
    exit_on_bad_arguments("train.py", Path(__file__).parent / "configs")
    main()
