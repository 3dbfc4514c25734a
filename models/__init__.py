"""Plants for tk_casadi: dm-control tasks and hand-derived symbolic dynamics.

This package knows nothing of learning. ``tk_casadi`` uses plants only through
:class:`models.base.Plant`.
"""

from models.base import Plant, PlantInputError, SaturatingReward, SymbolicPlant, augment_angles
from models.registry import UnknownPlantError, default_params, load, register, registered

__all__ = [
    "Plant",
    "PlantInputError",
    "SaturatingReward",
    "SymbolicPlant",
    "UnknownPlantError",
    "augment_angles",
    "default_params",
    "load",
    "register",
    "registered",
]
