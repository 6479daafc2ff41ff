"""Config schemas: typed dataclasses (Hydra structured configs) whose fields carry range rules.

``setting(default, ge=..., gt=..., le=..., lt=..., choices=..., each=..., help=...)`` makes a
field; ``check_settings(cfg, Schema)`` raises a one-line ``SettingError`` naming the first
setting that is missing or out of range; ``typed(node, Schema, prefix)`` types an open node
(extra keys allowed) and checks it; ``describe(error)`` is the one line for an OmegaConf
type or key error, built from the error's key, value and the schema's field type.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import (
    ConfigAttributeError,
    ConfigKeyError,
    InterpolationToMissingValueError,
    MissingMandatoryValue,
    OmegaConfBaseException,
    ValidationError,
)

from common.errors import SettingError

TYPE_NAMES = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


@dataclass(frozen=True)
class Rule:
    """The range (and the allowed values) of one setting."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple | None = None
    each: bool = False  # the rule applies to every element of a list setting

    def problem(self, value: Any) -> str | None:
        """Why ``value`` breaks the rule ("is not one of a, b", "must be >= 1"), or None."""
        if self.choices is not None and value not in self.choices:
            return f"is not one of {', '.join(map(str, self.choices))}"
        bounds = [
            (self.ge, ">=", lambda v, b: v >= b),
            (self.gt, ">", lambda v, b: v > b),
            (self.le, "<=", lambda v, b: v <= b),
            (self.lt, "<", lambda v, b: v < b),
        ]
        wanted = [f"{sign} {_show(bound)}" for bound, sign, _ in bounds if bound is not None]
        for bound, _, ok in bounds:
            if bound is not None and not ok(value, bound):
                return f"must be {' and '.join(wanted)}"
        return None


def setting(
    default: Any = MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: Sequence | None = None,
    each: bool = False,
    help: str | None = None,
) -> Any:
    """A schema field with its rule; list and dict defaults are copied per instance."""
    rule = Rule(ge, gt, le, lt, tuple(choices) if choices is not None else None, each)
    metadata = {"rule": rule, "help": help}
    if isinstance(default, list | dict):
        return field(default_factory=lambda: type(default)(default), metadata=metadata)
    return field(default=default, metadata=metadata)


def _show(value: Any) -> str:
    if isinstance(value, DictConfig | ListConfig):
        value = OmegaConf.to_container(value)
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return repr(value) if isinstance(value, str) else str(value)


def _schema_of(annotation: Any) -> type | None:
    """The dataclass of a field typed ``X`` or ``X | None``, else None."""
    if dataclasses.is_dataclass(annotation):
        return annotation
    for arg in typing.get_args(annotation):
        if dataclasses.is_dataclass(arg):
            return arg
    return None


def check_settings(cfg: DictConfig, schema: type, prefix: str = "") -> None:
    """Every field of ``schema`` in ``cfg``: present (not ``???``) and within its rule."""
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        key = f"{prefix}{f.name}"
        rule, help_text = f.metadata.get("rule"), f.metadata.get("help")
        if OmegaConf.is_missing(cfg, f.name):
            raise SettingError(missing_line(key, help_text))
        nested = _schema_of(hints[f.name])
        if rule is None and nested is None:
            continue  # nothing to check; do not resolve interpolations needlessly
        value = cfg[f.name]
        if value is None:
            continue
        if nested is not None:
            check_settings(value, nested, f"{key}.")
        if rule is not None:
            for item in value if rule.each else [value]:
                problem = rule.problem(item)
                if problem is None:
                    continue
                where = f"{key}={_show(value)}"
                what = f"{where}: {_show(item)} {problem}" if rule.each else f"{where} {problem}"
                hint = f" ({help_text})" if help_text else ""
                raise SettingError(f"{what}{hint}; fix the {key} override")


def typed(node: Any, schema: type, prefix: str, open: bool = True) -> DictConfig:
    """``node`` merged into ``schema``: its fields typed and checked; extra keys are kept
    (``open``) or refused with a one-line error."""
    base = OmegaConf.structured(schema)
    OmegaConf.set_struct(base, not open)
    try:
        merged = OmegaConf.merge(base, node)
    except OmegaConfBaseException as error:
        raise SettingError(describe(error, prefix)) from None
    check_settings(merged, schema, prefix)
    return merged


def missing_line(key: str, help_text: str | None = None) -> str:
    if help_text:
        return f"{key} is required: {help_text}"
    return f"missing required setting {key}: pass it on the command line, e.g. {key}=<value>"


def expected_type(error: OmegaConfBaseException) -> str | None:
    """What the schema wants where ``error`` happened ('an integer', ...), if it can tell."""
    owner, key = error.object_type, error.key
    annotation = None
    if dataclasses.is_dataclass(owner) and isinstance(key, str):
        annotation = typing.get_type_hints(owner).get(key)
    elif owner is list and error.ref_type is not None:  # an element of a typed list
        annotation = next(iter(typing.get_args(error.ref_type)), None)
    if annotation is None:
        return None
    options = [a for a in (typing.get_args(annotation) or (annotation,)) if a is not type(None)]
    if len(options) == 1 and options[0] in TYPE_NAMES:
        return TYPE_NAMES[options[0]]
    if typing.get_origin(options[0]) in (list, Sequence):
        return "a list, e.g. [1,5]"
    return None


def describe(error: OmegaConfBaseException, prefix: str = "") -> str:
    """One line for an OmegaConf error, from its attributes (never its message text)."""
    key = f"{prefix}{error.full_key}" if error.full_key else (prefix.rstrip(".") or "a setting")
    if isinstance(error, MissingMandatoryValue | InterpolationToMissingValueError):
        return missing_line(key)
    if isinstance(error, ConfigKeyError | ConfigAttributeError):
        return f"unknown setting {key}: check its spelling against the program's config"
    if isinstance(error, ValidationError):
        wanted = expected_type(error) or "of the type the setting needs"
        return f"{key}={_show(error.value)} is not {wanted}; fix the {key} override"
    return f"bad setting {key} ({type(error).__name__}); fix the {key} override"


def build(node: Any, key: str, **kwargs: Any) -> Any:
    """``hydra.utils.instantiate(node, **kwargs)``; a failure names the setting ``key``."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    from common.errors import MbrmError

    try:
        return instantiate(node, **kwargs)
    except InstantiationException as error:
        cause = error.__cause__
        if isinstance(cause, MbrmError):  # the object's own one-line error
            raise cause from None
        detail = f"{type(cause).__name__}: {cause}" if cause is not None else "it cannot be built"
        target = node.get("_target_") if isinstance(node, DictConfig | dict) else None
        raise SettingError(
            f"cannot build {key} ({target}): {' '.join(detail.split())}; check the {key}.* "
            "overrides"
        ) from error


def editable(frozen: type, name: str) -> type:
    """A plain (editable) schema copy of a frozen settings dataclass, tuples typed as lists:
    the fields, defaults and rules stay defined once, in ``frozen``."""
    hints = typing.get_type_hints(frozen)
    specs = []
    for f in dataclasses.fields(frozen):
        kind = hints[f.name]
        if typing.get_origin(kind) is tuple:
            items = list(f.default)
            kind = typing.List[typing.get_args(kind)[0]]  # noqa: UP006 (OmegaConf's spelling)
            spec = field(default_factory=lambda items=items: list(items), metadata=f.metadata)
        else:
            spec = field(default=f.default, metadata=f.metadata)
        specs.append((f.name, kind, spec))
    return dataclasses.make_dataclass(name, specs)


@dataclass
class PathsConfig:
    """Where everything generated goes (worlds, cache, members, results, Hydra's logs)."""

    root: str = "artifacts"
