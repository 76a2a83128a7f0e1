"""Balance controllers of the reduced biped, in physical units, behind one interface."""

from controllers.base import Controller
from controllers.joint_pd import JointPDGains, StandingJointPD

__all__ = ["Controller", "JointPDGains", "StandingJointPD"]
