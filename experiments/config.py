"""The schema of configs/evaluate.yaml and of its ``experiment`` group: types and ranges."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, ListConfig

from common.config_groups import group_config
from common.errors import SettingError
from common.settings import PathsConfig, check_settings, setting, typed
from data.devkit import SPLITS


@dataclass
class EnsembleConfig:
    """configs/ensemble/*.yaml: members as {model, variant, seeds} (ensemble.members)."""

    name: str = MISSING
    members: list[Any] = MISSING


@dataclass
class MemberWeightsConfig:
    fit: bool = True
    method: str = "mbrm"
    bandwidth: float = setting(2.0, gt=0)  # metres ADE
    prior: float = setting(0.1, ge=0)


@dataclass
class Figure1Config:
    enabled: bool = True
    tokens: Any = "auto"  # auto, or a list of "<instance>_<sample>" tokens
    count: int = setting(3, ge=1)
    k: int = setting(5, ge=1)
    methods: list[str] = setting(["topk", "mbrm"])
    radius: float = setting(40.0, gt=0)


@dataclass
class SubmissionOptions:
    method: str = "mbrm_ordered"
    overrides: dict[str, Any] = field(default_factory=dict)


@dataclass
class EvaluateConfig:
    """configs/evaluate.yaml."""

    ensemble: EnsembleConfig = MISSING
    experiment: Any = MISSING  # checked by the experiment's own schema (EXPERIMENT_SCHEMAS)
    paths: PathsConfig = field(default_factory=PathsConfig)
    name: str | None = None
    split: str = setting("val", choices=SPLITS)
    k: list[int] = setting([1, 5, 10], ge=1, each=True)
    force: bool = False
    submission: bool = False
    seed: int = setting(0, ge=0)
    device: str = "auto"
    threads: int | None = setting(1, ge=1)
    offroad: bool = True
    miss_threshold: float = setting(2.0, gt=0)
    oracle: bool = True
    samplers: list[str] = setting([])
    member_method: str = "topk"
    nms_threshold: Any = "auto"  # auto, or a number > 0 (metres ADE)
    nms_grid: list[float] = setting([0.5, 1.0, 2.0, 3.0, 4.0], gt=0, each=True)
    nms_threshold_option: str = "threshold"
    tune_split: str = setting("train_val", choices=SPLITS)
    tune_max_agents: int | None = setting(1000, ge=1)
    member_weights: MemberWeightsConfig = field(default_factory=MemberWeightsConfig)
    figure1: Figure1Config = field(default_factory=Figure1Config)
    submission_options: SubmissionOptions = field(default_factory=SubmissionOptions)


@dataclass
class Table1Config:
    name: str = "table1"
    default_name: str = MISSING


@dataclass
class SweepBase:
    model: str = MISSING
    seed: int = setting(0, ge=0)
    method: str = "topk"


@dataclass
class Table2Config:
    name: str = "table2"
    default_name: str = MISSING
    methods: list[str] = setting(["mbrm_paper", "mbrm"])
    compositions: list[str] = MISSING
    all_metrics: bool = False  # also off-road and true_* (slow; the table shows neither)


@dataclass
class PaperSensitivityConfig:
    """Algorithm 1 (``solver``) over a grid of its settings, next to ``reference``."""

    name: str = "paper_sensitivity"
    default_name: str = MISSING
    solver: str = "mbrm_paper"
    reference: str = "mbrm"
    steps: list[int] = setting([256, 1024], ge=1, each=True)
    lr: list[float] = setting([0.1, 0.5], gt=0, each=True)
    init: list[str] = setting(
        ["proposals", "gaussian"], choices=("proposals", "gaussian"), each=True
    )


@dataclass
class ProposalSweepConfig:
    name: str = "proposal_sweep"
    default_name: str = MISSING
    families: list[str] = MISSING
    variant: str = "deterministic"
    max_members_per_family: int = setting(6, ge=1)
    methods: list[str] = MISSING
    base: SweepBase = field(default_factory=SweepBase)
    all_metrics: bool = False  # also off-road and true_* (slow; Fig. 2 shows neither)


@dataclass
class MapRiskConfig:
    """MBRM (``method``) with risk {ade: 1, offroad: lambda} for each of ``lambdas``."""

    name: str = "map_risk"
    default_name: str = MISSING
    method: str = "mbrm_map"
    plain: str = "mbrm"  # the sampler of lambda = 0
    ks: list[int] = setting([5, 10], ge=1, each=True)
    lambdas: list[float] = setting([0.0, 0.25, 0.5, 1.0, 2.0, 5.0], ge=0, each=True)
    resolution: float = setting(0.5, gt=0)  # metres per cell of the drivable-area SDF
    margin: float = setting(50.0, ge=0)  # metres of off-road border around the drivable area
    sigma: float = setting(0.5, gt=0)  # metres: the width of the softplus penalty


@dataclass
class PgpAggregatorConfig:
    """PGP's members re-predicted with each of ``aggregators``, alone and pooled."""

    name: str = "pgp_aggregator"
    default_name: str = MISSING
    family: str = "pgp"
    aggregators: list[str] = setting(["kmeans", "mbrm"], choices=("kmeans", "mbrm"), each=True)
    ks: list[int] = setting([5, 10], ge=1, each=True)
    member_method: str = "topk"
    ensemble_method: str = "mbrm"


EXPERIMENT_SCHEMAS = {
    "table1": Table1Config,
    "table2": Table2Config,
    "proposal_sweep": ProposalSweepConfig,
    "paper_sensitivity": PaperSensitivityConfig,
    "map_risk": MapRiskConfig,
    "pgp_aggregator": PgpAggregatorConfig,
}

ConfigStore.instance().store(name="evaluate_schema", node=EvaluateConfig)


def check_evaluate_config(cfg: DictConfig) -> None:
    """Every setting of an evaluate run, before any work: types, ranges, sampler names."""
    check_settings(cfg, EvaluateConfig)
    name = cfg.experiment.name
    if name not in EXPERIMENT_SCHEMAS:
        raise SettingError(
            f"experiment.name={name!r} is not an experiment: use one of "
            f"{', '.join(EXPERIMENT_SCHEMAS)} (configs/experiment/*.yaml name them)"
        )
    typed(cfg.experiment, EXPERIMENT_SCHEMAS[name], "experiment.", open=False)
    threshold = cfg.nms_threshold
    if threshold != "auto" and not (
        isinstance(threshold, int | float) and not isinstance(threshold, bool) and threshold > 0
    ):
        raise SettingError(
            f"nms_threshold={threshold!r} is not auto or a number > 0 (metres ADE); "
            "fix the nms_threshold override"
        )
    tokens = cfg.figure1.tokens
    if tokens != "auto" and not (
        isinstance(tokens, ListConfig) and all(isinstance(t, str) for t in tokens)
    ):
        raise SettingError(
            f"figure1.tokens={tokens!r} is not auto or a list of '<instance>_<sample>' tokens"
        )
    for sampler in samplers_named(cfg):
        group_config("sampler", sampler)  # an unknown name fails here, before any work


def samplers_named(cfg: DictConfig) -> list[str]:
    """Every configs/sampler/ entry the run will build."""
    names = [*cfg.samplers, cfg.member_method]
    if cfg.member_weights.fit:
        names.append(cfg.member_weights.method)
    if cfg.submission:
        names.append(cfg.submission_options.method)
    experiment = cfg.experiment
    if experiment.name == "table2":
        names += list(experiment.methods)
    if experiment.name == "map_risk":
        names += [experiment.method, experiment.plain]
    if experiment.name == "pgp_aggregator":
        names += [experiment.member_method, experiment.ensemble_method]
    if experiment.name == "paper_sensitivity":
        names += [experiment.solver, experiment.reference]
    if experiment.name == "proposal_sweep":
        names += [*experiment.methods, experiment.base.method]
    return names
