"""A family's two scales: the demo's CPU settings or the official repository's, chosen by
``model.scale`` (``python train.py model=pgp model.scale=official``).

A model config writes each setting that differs between the scales as
``${by_scale:DEMO,OFFICIAL}``, so the two values stand side by side, and a key given on the
command line (``model.module.xy.hidden=48``) still wins over both.

Contract: the resolver ``by_scale`` returns its first argument when the config's
``model.scale`` (or, for a model config loaded on its own, ``scale``) is ``demo`` and its
second when it is ``official``; any other scale is one SettingError line naming the choices.
``register()`` is idempotent; importing common.config_groups calls it.
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, OmegaConf

from common.errors import SettingError

SCALES = ("demo", "official")


def chosen_scale(root: DictConfig) -> str:
    model = root.get("model")
    scale = model.get("scale") if isinstance(model, DictConfig) else root.get("scale")
    if scale not in SCALES:
        raise SettingError(
            f"model.scale={scale!r} is not a scale: use one of {', '.join(SCALES)} (demo: the "
            "CPU demo's settings, official: the official repository's)"
        )
    return scale


def by_scale(demo: Any, official: Any, *, _root_: DictConfig) -> Any:
    return demo if chosen_scale(_root_) == "demo" else official


def register() -> None:
    if not OmegaConf.has_resolver("by_scale"):
        OmegaConf.register_new_resolver("by_scale", by_scale)
