"""The paper's test conditions by name (docs/model.md §6.2): ground stiffness x sensing.

=====================  =====  =====================  ==========  ==============  =========
name                   alpha  noise + EKF            torque LPF  joint Coulomb   paper use
=====================  =====  =====================  ==========  ==============  =========
soft, medium, stiff    0.01,  off (exact state)      off         off             Fig. 6
                       0.1, 1                                                    noiseless
<ground>-noisy         same   published noise + EKF  30 Hz       published       Fig. 6 noisy
<ground>-noisy-no-     same   published noise + EKF  30 Hz       off             Fig. 8 (soft)
coulomb
=====================  =====  =====================  ==========  ==============  =========

In the study the controllers estimate through the momentum EKF in the noisy conditions and use
the exact state in the noiseless ones (the experiments' choice: ``eval.grid.estimator_for``).
"published" Coulomb friction is what the published
figures simulated (hips 4 N m, knees 0.4 N; see ``viscobal_env.config.COULOMB_PRESETS``).
"""

from __future__ import annotations

from dataclasses import dataclass

from viscobal_env.config import STIFFNESS_PRESETS, SimConfig
from viscobal_env.errors import ConfigError
from viscobal_env.model import BipedModel
from viscobal_env.sensors import NoiseParams, SensorModel

NOISY_TORQUE_FILTER_HZ = 30.0


@dataclass(frozen=True)
class Scenario:
    """One test condition of the study."""

    name: str
    alpha: float  # [-] ground stiffness multiplier, K = alpha * 2e5 N/m
    noisy: bool  # sensor noise + EKF + 30 Hz torque filter
    coulomb: bool  # joint Coulomb friction (published values); only with noise in the study

    def sim_config(self, **overrides) -> SimConfig:
        """The simulator configuration of this scenario (fields can be overridden)."""
        config = SimConfig(
            stiffness_multiplier=self.alpha,
            torque_filter_cutoff_hz=NOISY_TORQUE_FILTER_HZ if self.noisy else None,
            joint_coulomb="published" if self.coulomb else "off",
        )
        return config.replace(**overrides) if overrides else config

    def sensors(self, model: BipedModel, params: NoiseParams | None = None) -> SensorModel | None:
        """The sensor model (published noise by default), or None when noiseless."""
        if not self.noisy:
            return None
        return SensorModel(params or NoiseParams(), model, self.sim_config().stiffness)


def _build() -> dict[str, Scenario]:
    out = {}
    for ground, alpha in STIFFNESS_PRESETS.items():
        out[ground] = Scenario(ground, alpha, noisy=False, coulomb=False)
        out[f"{ground}-noisy"] = Scenario(f"{ground}-noisy", alpha, noisy=True, coulomb=True)
        out[f"{ground}-noisy-no-coulomb"] = Scenario(f"{ground}-noisy-no-coulomb", alpha, noisy=True, coulomb=False)
    return out


SCENARIOS: dict[str, Scenario] = _build()


def scenario(name: str) -> Scenario:
    """Look a scenario up by name; an unknown name lists the valid ones."""
    if name not in SCENARIOS:
        raise ConfigError(f"unknown scenario {name!r}; valid names are {sorted(SCENARIOS)}")
    return SCENARIOS[name]
