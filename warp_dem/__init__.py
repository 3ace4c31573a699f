"""warp_dem: discrete element method for wet, cohesive granular materials on NVIDIA Warp."""

from .builder import ModelBuilder
from .errors import CapacityError, SimulationUnstable
from .laws import SJKR, ContactLaw, EasoBridge
from .materials import Material
from .model import Model
from .simulator import Simulator

__all__ = ["SJKR", "CapacityError", "ContactLaw", "EasoBridge", "Material", "Model", "ModelBuilder",
           "SimulationUnstable", "Simulator"]
__version__ = "0.1.0"
