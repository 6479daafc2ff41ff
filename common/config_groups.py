"""Config-group files read one by one: ``configs/<group>/<name>.yaml`` as a plain dict.

For settings that name several entries of a group at once (evaluate's ``samplers``, Table II's
``compositions``), which one Hydra group choice cannot express.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

from common.errors import UsageError
from common.scale import register as register_scale_resolver

register_scale_resolver()  # ${by_scale:DEMO,OFFICIAL} in configs/model/*.yaml
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def group_names(group: str, config_dir: Path = CONFIG_DIR) -> list[str]:
    return sorted(p.stem for p in (Path(config_dir) / group).glob("*.yaml"))


def group_config(group: str, name: str, config_dir: Path = CONFIG_DIR) -> dict:
    """The entry ``name`` of ``group``, resolved; an unknown name lists the valid ones."""
    path = Path(config_dir) / group / f"{name}.yaml"
    if not path.is_file():
        valid = ", ".join(group_names(group, config_dir)) or "(none found)"
        raise UsageError(f"unknown {group} {name!r} ({path} missing); valid: {valid}")
    return dict(OmegaConf.to_container(OmegaConf.load(path), resolve=True) or {})
