"""warp_dem: discrete element method for wet, cohesive granular materials on NVIDIA Warp."""

from .builder import ModelBuilder
from .checkpoint import CheckpointError
from .errors import CapacityError, PlausibilityWarning, SimulationUnstable
from .laws import SJKR, ContactLaw, EasoBridge
from .materials import Material
from .model import Model
from .ordering import spatial_order
from .simulator import Simulator

__all__ = ["SJKR", "CapacityError", "CheckpointError", "ContactLaw", "EasoBridge", "Material", "Model",
           "ModelBuilder", "PlausibilityWarning", "SimulationUnstable", "Simulator", "spatial_order"]
__version__ = "0.1.0"

_SUBMODULES = ("io", "metrics", "scenes")


def __getattr__(name):
    # Subpackages load on first use (``wd.scenes``, ``wd.metrics``, ``wd.io``): nothing heavy at import.
    if name in _SUBMODULES:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
