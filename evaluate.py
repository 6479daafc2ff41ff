"""Compose ensembles from members' proposal files, run the samplers, write tables and figures.

    python evaluate.py                          # Table I on 4x_mixed (val split)
    python evaluate.py ensemble=3x_pgp          # Table I on another ensemble
    python evaluate.py experiment=table2        # Table II: compositions with MBRM
    python evaluate.py experiment=proposal_sweep  # Fig. 2
    python evaluate.py submission=true          # + submission.json (devkit format)

Results go to <paths.root>/results/<name>/ (table.md, table.csv, results.json,
figures/), written under a temp name and renamed; force=true replaces them.
Bad input ends with one line on stderr and exit status 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
PROJECT_PACKAGES = {"data", "models", "ensemble", "sampling", "metrics"}


def run(cfg: DictConfig) -> Path:
    """Run the configured experiment and write its result folder; returns its path."""
    from ensemble.errors import EnsembleError
    from ensemble.experiments import EXPERIMENTS, Workbench
    from ensemble.results import ResultFolder

    if cfg.get("threads"):
        import torch

        torch.set_num_threads(int(cfg.threads))
    experiment = str(cfg.experiment.name)
    if experiment not in EXPERIMENTS:
        raise EnsembleError(
            f"unknown experiment {experiment!r}; valid: {', '.join(sorted(EXPERIMENTS))}"
        )
    from data.devkit import SPLITS  # the devkit's prediction-challenge splits

    for key in ("split", "tune_split"):
        if str(cfg[key]) not in SPLITS:
            raise EnsembleError(
                f"{key}={cfg[key]} is not a prediction split: use one of {', '.join(SPLITS)}"
            )
    from ensemble.samplers import sampler_config

    for name in cfg.samplers:
        sampler_config(CONFIG_DIR, str(name))  # unknown names fail before any work
    name = str(cfg.name) if cfg.name is not None else str(cfg.experiment.default_name)
    folder = ResultFolder(Path(cfg.paths.root) / "results", name, force=bool(cfg.force))
    folder.check()  # before the work: existing results without force, unwritable folder

    outcome = EXPERIMENTS[experiment](Workbench(cfg, CONFIG_DIR))
    outcome.results["name"] = name
    outcome.results["config"] = OmegaConf.to_container(cfg, resolve=True)
    final = folder.write(outcome.results, figures=outcome.figures, extra=outcome.submission)
    print((final / "table.md").read_text())
    for note in outcome.notes:
        print(f"note: {note}")
    print(f"results: {final}")
    return final


def is_project_error(exc: BaseException) -> bool:
    """Errors raised on purpose by the project's packages (one-line messages)."""
    return type(exc).__module__.split(".")[0] in PROJECT_PACKAGES


@hydra.main(config_path="configs", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except Exception as exc:
        if not is_project_error(exc):
            raise
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


def precheck_overrides(arguments: list[str]) -> str | None:
    """One-line messages for what Hydra would answer with a multi-line report: malformed
    overrides, unknown ensemble/experiment names, a paths.root that cannot be a folder.
    None when the arguments look fine."""
    from cli import precheck_arguments

    return precheck_arguments(arguments, CONFIG_DIR)


if __name__ == "__main__":
    problem = precheck_overrides(sys.argv[1:])
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        sys.exit(2)
    main()
