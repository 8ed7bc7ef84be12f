"""Dagster settings built from the domain's: each field of a run's config names the place in a domain dataclass (a
dotted path, e.g. `cnn.width`, `iou.short`) its value goes to, and takes its default and type from there. So every
default is written once, in the domain code, and `domain_of` gives the domain code the dataclass a run asked for.

Settings that change how fast, not what, are marked so on the field (`resources.compute.HOW_NOT_WHAT`), where the
staleness rule reads it.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from dagster import Config
from pydantic import Field, create_model

_DOMAIN: dict[type, tuple[Any, dict[str, str]]] = {}  # each settings class: its domain default and each field's place


def _at(value: Any, path: str) -> tuple[Any, Any]:
    """(type, value) at a dotted path of a dataclass instance (a dataclass field, or a dict's key)."""
    hint: Any = type(value)
    for part in path.split("."):
        if isinstance(value, dict):
            value = value[part]
            hint = type(value)
        else:
            hint = typing.get_type_hints(type(value))[part]
            value = getattr(value, part)
    return hint, value


def _put(value: Any, path: str, new: Any) -> Any:
    """`value` with `new` at the dotted path (dataclasses replaced, dicts copied)."""
    head, _, rest = path.partition(".")
    inner = value[head] if isinstance(value, dict) else getattr(value, head)
    placed = _put(inner, rest, new) if rest else new
    return {**value, head: placed} if isinstance(value, dict) else dataclasses.replace(value, **{head: placed})


def settings(
    name: str,
    domain: Any,
    places: dict[str, tuple[str, str] | tuple[str, str, dict]],
    base: type[Config] = Config,
    **own: tuple[Any, Any],
) -> type[Config]:
    """A Config class named `name`: a field for each `places` entry, {field: (path into `domain`, description[, pydantic
    bounds such as {"gt": 0}])}, its default and type those of the domain default `domain` there; `own` adds the
    asset's own fields (type, Field) that no domain code takes (a check's bound, a figure's size)."""
    fields: dict[str, Any] = {}
    for field, (path, description, *bounds) in places.items():
        hint, default = _at(domain, path)
        fields[field] = (hint, Field(default, description=description, **(bounds[0] if bounds else {})))
    made = create_model(name, __base__=base, __module__=_caller_module(), **fields, **own)
    _DOMAIN[made] = (domain, {field: place[0] for field, place in places.items()})
    return made


def domain_of(config: Config) -> Any:
    """The domain dataclass a run's settings ask for: the domain default with each field's value at its place."""
    cls = next(c for c in type(config).__mro__ if c in _DOMAIN)
    domain, places = _DOMAIN[cls]
    for field, path in places.items():
        domain = _put(domain, path, getattr(config, field))
    return domain


def _caller_module() -> str:
    """The module that called `settings` (where the class is said to live, as if written there)."""
    import inspect

    frame = inspect.currentframe()
    caller = frame.f_back.f_back if frame and frame.f_back else None
    return caller.f_globals.get("__name__", __name__) if caller else __name__
