"""The lowest layer of configuration: :class:`ConfigError` and :func:`dataclass_from` (a
config section's dict -> a settings dataclass). Any module may import it; it imports no other
occjax module (``occjax.config``, which loads and checks configs, re-exports both)."""

from __future__ import annotations

import dataclasses
from typing import Any

import ml_collections


class ConfigError(ValueError):
    """A config name, file or override is wrong; the message says what and where."""


def dataclass_from(cls, values: Any, where: str):
    """A settings dataclass ``cls`` from a config section's dict (lists become tuples, nested
    dataclass fields are built the same way); ConfigError naming ``where.key`` for an unknown
    field or a value its ``__post_init__`` rejects (with the value and what is allowed)."""
    if isinstance(values, ml_collections.ConfigDict):
        values = values.to_dict()
    if not isinstance(values, dict):
        raise ConfigError(f"{where}={values!r}: must be a section of {cls.__name__} fields")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{where} has keys {', '.join(unknown)} that {cls.__name__} does not "
                          f"have; keys there: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in values.items():
        nested = _dataclass_type(cls, fields[name])
        is_section = isinstance(value, (dict, ml_collections.ConfigDict))
        kwargs[name] = (dataclass_from(nested, value, f"{where}.{name}")
                        if nested is not None and is_section else _tuples(value))
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        # the dataclass names its field as Class.field: say where it is in the config instead
        message = str(err).replace(f"{cls.__name__}.", f"{where}.")
        raise ConfigError(message if f"{where}." in message else f"{where}: {message}") from None


def _tuples(value: Any) -> Any:
    return tuple(_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


def _dataclass_type(cls, field) -> type | None:
    """The dataclass type of a field of ``cls`` (None when it is not one)."""
    default = field.default
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        return type(default)
    factory = field.default_factory
    if factory is not dataclasses.MISSING and dataclasses.is_dataclass(factory):
        return factory
    return None
