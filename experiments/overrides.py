"""`--set KEY=VALUE`: any field of a run's config, named by its dotted key in `config.json`.

    python -m experiments.train ... --set iteration.turn_length=100 --set iteration.learner.sac.hidden=256,256

A value is read by the field's declared type: numbers, `true`/`false`, one of a Literal's choices,
comma-separated numbers for a tuple, `none` where the field may be None. The result is checked by
the config's own validation, and a resumed run must be given the same settings (its `config.json`
holds them). What each network observes is derived from the task and the method, so it is not a
setting; nor is a key that has a flag of its own (use the flag).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import types
import typing
from typing import Any, Literal

from r3l_jax.config import ObsSpec


class SettingError(ValueError):
    """A `--set` the config cannot take; the message says why and what it can take."""


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _optional_part(hint: Any) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        parts = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        if len(parts) == 1:
            return parts[0], len(parts) < len(typing.get_args(hint))
    return hint, False


def _is_group(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def _is_observation_field(cls: type, name: str) -> bool:
    hint = _field_types(cls).get(name)
    return hint is not None and _optional_part(hint)[0] is ObsSpec


def settable_keys(config: Any, prefix: str = "") -> list[str]:
    """Every dotted key `--set` can take in `config` (a nested frozen dataclass)."""
    keys = []
    for field in dataclasses.fields(config):
        if _is_observation_field(type(config), field.name):
            continue
        value, key = getattr(config, field.name), f"{prefix}{field.name}"
        keys += settable_keys(value, f"{key}.") if _is_group(value) else [key]
    return keys


def _field_names(group: Any) -> list[str]:
    """The settable fields of one group, a group within it as 'name.*'."""
    return [
        f"{field.name}.*" if _is_group(getattr(group, field.name)) else field.name
        for field in dataclasses.fields(group)
        if not _is_observation_field(type(group), field.name)
    ]


def _parse_scalar(key: str, hint: Any, text: str) -> Any:
    if typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        if text not in choices:
            raise SettingError(f"{key} must be one of {', '.join(map(str, choices))}; got {text!r}")
        return text
    if hint is bool:
        lowered = text.lower()
        if lowered not in ("true", "false"):
            raise SettingError(f"{key} must be true or false; got {text!r}")
        return lowered == "true"
    if hint in (int, float):
        try:
            number = float(text)
        except ValueError:
            raise SettingError(f"{key} must be a number ({hint.__name__}); got {text!r}") from None
        if hint is float:
            return number
        if not number.is_integer():
            raise SettingError(f"{key} must be a whole number; got {text!r}")
        return int(number)
    if hint is str:
        return text
    raise SettingError(f"{key} holds a {hint} and cannot be set from the command line")


def parse_value(key: str, hint: Any, text: str) -> Any:
    """`text` read as a value of the type `hint` (the field `key`'s declared type)."""
    hint, may_be_none = _optional_part(hint)
    if may_be_none and text.lower() == "none":
        return None
    if typing.get_origin(hint) is tuple:
        element = typing.get_args(hint)[0]
        items = text.strip("()[] ").split(",")
        return tuple(_parse_scalar(key, element, item.strip()) for item in items if item.strip())
    return _parse_scalar(key, hint, text)


def _unknown_key(config: Any, key: str) -> SettingError:
    group, known = config, []
    for part in key.split("."):
        if _is_group(group) and _is_observation_field(type(group), part):
            return SettingError(f"{key} is what a network observes: the task and the method set it")
        child = getattr(group, part, None) if _is_group(group) else None
        if not _is_group(child):
            break
        group, known = child, [*known, part]
    where = ".".join(known)
    choices = ", ".join(_field_names(group))
    if where == key:
        return SettingError(f"{key} is a group of settings; set one of them: {choices}")
    close = difflib.get_close_matches(key, settable_keys(config), n=1)
    guess = f" (did you mean {close[0]}?)" if close else ""
    return SettingError(f"no setting {key!r}{guess}; the settings of {where or 'a run'}: {choices}")


def _declared_type(config: Any, key: str) -> Any:
    group = config
    *path, name = key.split(".")
    for part in path:
        group = getattr(group, part)
    return _field_types(type(group))[name]


def parse_settings(config: Any, assignments: list[str], fixed: dict[str, str]) -> dict[str, Any]:
    """{dotted key: value} from 'KEY=VALUE' strings. `fixed` maps each key that is set another way
    (its own flag, or the task) to how: those are refused, so that no key is set two ways."""
    keys = set(settable_keys(config))
    settings = {}
    for assignment in assignments:
        key, sign, text = assignment.partition("=")
        key = key.strip()
        if not sign or not key:
            raise SettingError(f"--set takes KEY=VALUE, got {assignment!r}")
        if key in fixed:
            raise SettingError(f"{key} is not a --set setting: {fixed[key]}")
        if key not in keys:
            raise _unknown_key(config, key)
        if key in settings:
            raise SettingError(f"{key} is set twice")
        settings[key] = parse_value(key, _declared_type(config, key), text.strip())
    return settings


def with_values(config: Any, values: dict[str, Any]) -> Any:
    """`config` with each dotted key replaced by its value; every dataclass on the way re-validates."""
    direct = {key: value for key, value in values.items() if "." not in key}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in values.items():
        if "." in key:
            head, rest = key.split(".", 1)
            nested.setdefault(head, {})[rest] = value
    changes = direct | {head: with_values(getattr(config, head), inner) for head, inner in nested.items()}
    return dataclasses.replace(config, **changes) if changes else config


def from_json(hint: Any, value: Any, where: str) -> Any:
    """The config of type `hint` that `checkpoint.config_to_dict` wrote as `value` (lists back to
    tuples, dicts back to dataclasses); a key the dict lacks takes the dataclass default."""
    hint, may_be_none = _optional_part(hint)
    if value is None:
        if may_be_none:
            return None
        raise SettingError(f"{where} is null, which it may not be")
    if dataclasses.is_dataclass(hint):
        field_types = _field_types(hint)
        unknown = sorted(set(value) - set(field_types))
        if unknown:
            raise SettingError(f"{where} has keys this version does not know: {', '.join(unknown)}")
        return hint(**{name: from_json(field_types[name], item, f"{where}.{name}") for name, item in value.items()})
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        elements = [args[0]] * len(value) if args[-1] is Ellipsis else args
        if len(elements) != len(value):
            raise SettingError(f"{where} has {len(value)} items, not {len(elements)}")
        return tuple(
            from_json(element, item, f"{where}[{i}]") for i, (element, item) in enumerate(zip(elements, value))
        )
    return float(value) if hint is float else value
