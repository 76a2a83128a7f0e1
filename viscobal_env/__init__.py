"""viscobal: balance control of a planar biped on visco-elastic ground, as a benchmark."""

from viscobal_env.config import SimConfig
from viscobal_env.model import BipedModel, ModelTerms
from viscobal_env.robot import BipedParams
from viscobal_env.sim import Simulator, study_initial_state

__version__ = "0.1.0"

ENV_ID = "VisoElasticBalance-v0"
ENV_ALIAS = "ViscoElasticBalance-v0"
RESIDUAL_ENV_ID = "VisoElasticBalanceResidual-v0"
RESIDUAL_ENV_ALIAS = "ViscoElasticBalanceResidual-v0"
MAX_EPISODE_STEPS = 6000  # 6 s of 1 ms control steps


def _register() -> None:
    from gymnasium.envs.registration import register, registry

    for env_id in (ENV_ID, ENV_ALIAS):
        if env_id not in registry:
            register(
                id=env_id,
                entry_point="viscobal_env.biped_env:VisoElasticBalanceEnv",
                # gym.make_vec(..., vectorization_mode="vector_entry_point"): N robots, one compiled call per step
                vector_entry_point="viscobal_env.vector_env:VisoElasticBalanceVectorEnv",
                max_episode_steps=MAX_EPISODE_STEPS,
            )
    for env_id in (RESIDUAL_ENV_ID, RESIDUAL_ENV_ALIAS):
        if env_id not in registry:
            register(
                id=env_id,
                # a string entry point: the env package never imports the agents layer
                entry_point="agents.residual:VisoElasticBalanceResidualEnv",
                max_episode_steps=MAX_EPISODE_STEPS,
            )


_register()

__all__ = [
    "ENV_ALIAS",
    "ENV_ID",
    "RESIDUAL_ENV_ALIAS",
    "RESIDUAL_ENV_ID",
    "BipedModel",
    "BipedParams",
    "ModelTerms",
    "SimConfig",
    "Simulator",
    "__version__",
    "study_initial_state",
]
