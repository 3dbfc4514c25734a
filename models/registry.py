"""Registry of plants: ``load(name, **overrides)`` builds a plant from its parameters.

Each plant module registers a factory together with the frozen dataclass of its
physical parameters. Overrides are checked against that dataclass's fields, so a
misspelt parameter fails with the list of valid names instead of being ignored.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from models.base import Plant
from tk_casadi.errors import OptionError, OptionTypeError, UnknownPlantError

__all__ = ["UnknownPlantError", "load", "register", "registered", "default_params"]


@dataclasses.dataclass(frozen=True)
class _Entry:
    factory: Callable[[Any], Plant]
    params_type: type
    description: str


_REGISTRY: dict[str, _Entry] = {}


def register(name: str, params_type: type, description: str = ""):
    """Class/function decorator: register ``factory(params) -> Plant`` under ``name``."""
    if not dataclasses.is_dataclass(params_type):
        raise OptionTypeError(f"params_type for {name!r} must be a dataclass")

    def deco(factory):
        if name in _REGISTRY:
            raise OptionError(f"plant {name!r} is registered twice")
        _REGISTRY[name] = _Entry(factory, params_type, description)
        return factory

    return deco


def registered() -> tuple[str, ...]:
    """Names of all registered plants, sorted."""
    _import_all()
    return tuple(sorted(_REGISTRY))


def default_params(name: str):
    """The default parameter dataclass of plant ``name``."""
    return _entry(name).params_type()


def load(name: str, params=None, **overrides) -> Plant:
    """Build plant ``name``; ``overrides`` replace fields of its default parameters.

    Examples
    --------
    >>> import models
    >>> plant = models.load("cartpole_symbolic", pole_mass=1.0)
    >>> plant.params.pole_mass
    1.0
    """
    entry = _entry(name)
    base = entry.params_type() if params is None else params
    if not isinstance(base, entry.params_type):
        raise OptionTypeError(f"{name}: params must be a {entry.params_type.__name__}")
    fields = {f.name for f in dataclasses.fields(entry.params_type)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise OptionTypeError(
            f"{name}: unknown parameter(s) {unknown}; valid parameters are {sorted(fields)}"
        )
    return entry.factory(dataclasses.replace(base, **overrides))


def _entry(name: str) -> _Entry:
    _import_all()
    try:
        return _REGISTRY[name]
    except KeyError:
        hint = ""
        if name.startswith("gymnasium:"):
            hint = ("; other Gymnasium environments: build models.gymnasium.GymnasiumPlant "
                    "(and register it, see docs/developing.md)")
        raise UnknownPlantError(
            f"no plant named {name!r}; registered plants: {sorted(_REGISTRY)}{hint}"
        ) from None


def _import_all() -> None:
    # Importing the plant modules runs their @register decorators.
    import models.plants  # noqa: F401
