"""Concrete plants. Importing this package registers every plant module listed here."""

import importlib

# Each module registers itself on import; a module listed here that does not exist
# yet is an error, so keep the list in step with the files.
_MODULES: tuple[str, ...] = ("cartpole", "mountain_car", "quadcopter", "helicopter",
                           "pendulum")

for _name in _MODULES:
    importlib.import_module(f"models.plants.{_name}")
