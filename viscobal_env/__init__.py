"""viscobal: balance control of a planar biped on visco-elastic ground, as a benchmark."""

from viscobal_env.config import SimConfig
from viscobal_env.model import BipedModel, ModelTerms
from viscobal_env.robot import BipedParams
from viscobal_env.sim import Simulator, study_initial_state

__version__ = "0.1.0"

__all__ = ["BipedModel", "BipedParams", "ModelTerms", "SimConfig", "Simulator", "study_initial_state", "__version__"]
