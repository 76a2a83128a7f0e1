"""Balance controllers of the reduced biped, in physical units, behind one interface."""

from controllers.adm_ctrl import AdmCtrl
from controllers.base import Controller
from controllers.ekf import EkfParams, MomentumEKF
from controllers.estimation import Estimate, KinematicEstimator
from controllers.joint_pd import JointPDGains, StandingJointPD
from controllers.lqr_tuning import AdmCtrlGains, TsidAdmGains, TsidFlexKGains, TsidRigidGains
from controllers.registry import CONTROLLERS, gain_sets, make_controller
from controllers.tsid_adm import TsidAdm
from controllers.tsid_flex_k import TsidFlexK
from controllers.tsid_rigid import TsidRigid

__all__ = [
    "CONTROLLERS",
    "AdmCtrl",
    "AdmCtrlGains",
    "Controller",
    "EkfParams",
    "Estimate",
    "JointPDGains",
    "KinematicEstimator",
    "MomentumEKF",
    "StandingJointPD",
    "TsidAdm",
    "TsidAdmGains",
    "TsidFlexK",
    "TsidFlexKGains",
    "TsidRigid",
    "TsidRigidGains",
    "gain_sets",
    "make_controller",
]
