"""Experiments by ``experiment.name``: one module and one yaml each, and nothing else lists
them. configs/experiment/<name>.yaml holds the experiment's settings (``name: <name>``,
``default_name``: its result folder); experiments/<name>.py exports

- ``Schema``: the dataclass of those settings (derived from config.ExperimentConfig);
- ``samplers(experiment) -> list[str]``: the configs/sampler/ entries it builds;
- ``run(bench: Workbench) -> Outcome``: its rows and the rest of its results.json;
- ``findings(results) -> dict``: what the rows show (orderings, best settings, the
  paper's numbers beside ours), written into results.json as ``findings``;
- ``markdown(results) -> str``: its table and findings as markdown, written into
  results.json as ``markdown`` (the document block of its results: tools/readme.py).

Optionally ``READS_POOL = True``: the experiment reads evaluate.py's ``pool=`` (a list of
prediction files; experiments.config.check_pool requires it there and refuses it elsewhere).

A module is imported when the experiment is checked or run: some pull in heavy modules (the
map-aware risk the devkit's map tools, the PGP aggregator the member models)."""

from __future__ import annotations

import importlib
from types import ModuleType

from common.config_groups import group_names
from common.errors import SettingError

PARTS = ("Schema", "samplers", "run", "findings", "markdown")


def experiment(name: str) -> ModuleType:
    """The module of experiment ``name``: experiments.<name>, checked for its parts."""
    path = f"experiments.{name}"
    try:
        found = importlib.import_module(path)
    except ModuleNotFoundError as err:
        if not path.startswith(str(err.name)):
            raise  # the module exists, and one of its own imports is missing
        raise SettingError(
            f"experiment.name={name!r} is not an experiment (no module {path}): use one of "
            f"{', '.join(group_names('experiment'))} (configs/experiment/*.yaml name them)"
        ) from None
    missing = [part for part in PARTS if not hasattr(found, part)]
    if missing:
        raise SettingError(
            f"experiment.name={name!r}: module {path} is not an experiment, it lacks "
            f"{', '.join(missing)} (experiments/registry.py lists what one exports)"
        )
    return found
