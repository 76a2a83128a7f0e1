"""Controllers by name, with their tuned gain sets loaded from the versioned gain file.

The gain file ``controllers/data/gains.json`` is written by ``viscobal tune``
(``controllers.lqr_tuning.write_gain_file``) and holds, per controller and per ground
stiffness alpha, the study's gain sets ordered by w_u (7 each; 1 for Adm-Ctrl). For an alpha
the file does not hold, the sets are designed on the fly by the same code.
"""

from __future__ import annotations

import difflib
from functools import lru_cache
from pathlib import Path

from controllers.adm_ctrl import AdmCtrl
from controllers.ekf import MomentumEKF
from controllers.lqr_tuning import NOMINAL_STIFFNESS, GainSet, load_gain_file, tune_all
from controllers.tsid_adm import TsidAdm
from controllers.tsid_flex_k import TsidFlexK
from controllers.tsid_rigid import TsidRigid
from viscobal_env.errors import ConfigError
from viscobal_env.model import BipedModel
from viscobal_env.validation import check_positive

GAIN_FILE = Path(__file__).with_name("data") / "gains.json"

#: Registered name -> (controller class, key of its gain sets in the gain file).
CONTROLLERS: dict[str, tuple[type, str]] = {
    "tsid-rigid": (TsidRigid, "tsid_rigid"),
    "adm-ctrl": (AdmCtrl, "adm_ctrl"),
    "tsid-adm": (TsidAdm, "tsid_adm"),
    "tsid-flex-k": (TsidFlexK, "tsid_flex_k"),
}
#: Controllers that are given the nominal contact stiffness K = alpha * 2e5 N/m.
_STIFFNESS_AWARE = (TsidAdm, TsidFlexK)


def check_controller_name(name: str) -> None:
    """Raise ``ConfigError`` listing the registered names (and the closest one) if unknown."""
    if not isinstance(name, str) or name not in CONTROLLERS:
        close = difflib.get_close_matches(name, list(CONTROLLERS), n=1) if isinstance(name, str) else []
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"controller must be one of {sorted(CONTROLLERS)}, got {name!r}{hint}")


@lru_cache(maxsize=1)
def _gain_file() -> dict[str, list[GainSet]]:
    return load_gain_file(GAIN_FILE)


def gain_sets(name: str, alpha: float) -> list[GainSet]:
    """The study's gain sets of controller ``name`` for ground stiffness ``alpha``, by w_u."""
    check_controller_name(name)
    check_positive("alpha", alpha, "[-] (K = alpha * 2e5 N/m)")
    key = CONTROLLERS[name][1]
    sets = [s for s in _gain_file()[key] if s.alpha == alpha]
    return sets if sets else _designed(float(alpha))[key]


@lru_cache(maxsize=256)
def _designed(alpha: float) -> dict[str, list[GainSet]]:
    """The gain sets of every controller designed for an alpha the gain file lacks.

    No Riccati equation is solved here after the first alpha of a process: the LQR gains do not
    depend on the ground (``lqr_tuning.lqr_gains`` solves each once), only TSID-Adm's K_f does,
    so a new alpha costs under a millisecond (it cost ~20 ms alone, ~0.3 s on a loaded machine,
    while every alpha re-solved the 21 of them).
    """
    return tune_all([alpha])


ESTIMATORS = ("kinematic", "ekf")


def make_controller(
    name: str,
    *,
    gain_index: int = 0,
    alpha: float = 1.0,
    model: BipedModel | None = None,
    estimator: str = "kinematic",
    gain_scale: float = 1.0,
    **options,
):
    """Build controller ``name`` with its gain set ``gain_index`` for stiffness ``alpha``.

    Args:
        name: one of ``CONTROLLERS``.
        gain_index: index into ``gain_sets(name, alpha)`` (0 = the largest w_u, softest gains).
        alpha: ground stiffness multiplier the gains are designed for.
        model: the controller's model; a fresh ``BipedModel`` by default.
        estimator: "kinematic" (estimates = measurements, the noiseless study) or "ekf" (the
            momentum EKF with the published covariances, the noisy study).
        gain_scale: every gain of the set multiplied by this factor > 0 (1 = as designed; a
            sensitivity probe, e.g. 1 + 1e-12 to check that no verdict hinges on rounding).
        options: passed to the controller's constructor (e.g. ``paper_form=True``); TSID-Adm
            and TSID-Flex-K get ``contact_stiffness = alpha * 2e5`` N/m unless given.

    Raises:
        ConfigError: unknown name or estimator, or gain_index out of range (the message gives
            the range).
    """
    sets = gain_sets(name, alpha)
    if isinstance(gain_index, bool) or not isinstance(gain_index, int) or not 0 <= gain_index < len(sets):
        raise ConfigError(f"gain_index for {name!r} must be an integer in [0, {len(sets) - 1}], got {gain_index!r}")
    if estimator not in ESTIMATORS:
        raise ConfigError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    model = model if model is not None else BipedModel()
    if estimator == "ekf":
        options["estimator"] = MomentumEKF(model)
    cls = CONTROLLERS[name][0]
    if cls in _STIFFNESS_AWARE:
        options.setdefault("contact_stiffness", alpha * NOMINAL_STIFFNESS)
    gains = sets[gain_index].gains
    if gain_scale != 1.0:
        check_positive("gain_scale", gain_scale, "[-]")
        gains = type(gains).from_array(gains.to_array() * gain_scale, design=gains.design)
    return cls(gains, model, **options)
