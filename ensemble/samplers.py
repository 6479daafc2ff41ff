"""Samplers by config name: ``configs/sampler/<name>.yaml`` -> a callable.

evaluate.py lists several samplers at once, which a single Hydra group choice
cannot express, so the entries are read here. An entry is either a Hydra object
(``_target_``, instantiated with the overrides merged in) or ``{name, **options}``
passed to ``sampling.get_sampler``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from ensemble.errors import EnsembleError

Sampler = Callable[..., Any]


def sampler_names(config_dir: str | Path) -> list[str]:
    return sorted(p.stem for p in (Path(config_dir) / "sampler").glob("*.yaml"))


def sampler_config(config_dir: str | Path, name: str) -> dict:
    path = Path(config_dir) / "sampler" / f"{name}.yaml"
    if not path.is_file():
        valid = ", ".join(sampler_names(config_dir)) or "(none found)"
        raise EnsembleError(f"unknown sampler {name!r} ({path} missing); valid: {valid}")
    loaded = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    return dict(loaded or {})


def build_sampler(
    config_dir: str | Path,
    name: str,
    overrides: Mapping[str, Any] | None = None,
    seed: int | None = None,
) -> Sampler:
    """The sampler named by ``configs/sampler/<name>.yaml`` with ``overrides`` applied.

    ``seed`` replaces the entry's own ``seed`` (when it has one), so evaluate's single
    seed drives every random sampler.
    """
    entry = {**sampler_config(config_dir, name), **dict(overrides or {})}
    if seed is not None and "seed" in entry:
        entry["seed"] = int(seed)
    if "_target_" in entry:
        from hydra.utils import instantiate

        return instantiate(entry)
    import sampling

    options = dict(entry)
    sampler_name = options.pop("name", name)
    return sampling.get_sampler(sampler_name, **options)


def sampler_family(config_dir: str | Path, name: str) -> str:
    """The underlying ``get_sampler`` name of an entry (e.g. mbrm_paper -> mbrm)."""
    entry = sampler_config(config_dir, name)
    return str(entry.get("name", name))
