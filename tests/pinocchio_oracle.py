"""The reduced biped built independently with pinocchio, as an oracle for the closed form.

The tree mirrors the published ``hrp2_reduced.py``: a planar root joint whose frame maps
local (x, y, z) to world (y, z, x), hips revolute about world X, prismatic knees along the
thigh's Z, ankle frames at the contact points.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from viscobal_env.robot import BipedParams


def build_pinocchio_model(params: BipedParams) -> tuple[pin.Model, dict[str, int]]:
    """Return the pinocchio model and the frame ids of the two ankles."""
    model = pin.Model()
    model.gravity.linear = np.array([0.0, 0.0, -params.gravity])
    r0 = pin.rpy.rpyToMatrix(np.pi / 2, 0, 0) @ pin.rpy.rpyToMatrix(0, np.pi / 2, 0)
    base = model.addJoint(0, pin.JointModelPlanar(), pin.SE3(r0, np.zeros(3)), "waist_joint")
    # Base inertia in the rotated joint frame: local (x, y) = world (y, z), local z = world x.
    base_com = np.array([params.base_com_y, params.base_com_z, 0.0])
    base_inertia = np.diag([0.3, 0.3, params.base_inertia])
    model.appendBodyToJoint(base, pin.Inertia(params.base_mass, base_com, base_inertia), pin.SE3.Identity())
    frames = {}
    for side, sigma in (("r", -1.0), ("l", 1.0)):
        hip_pos_local = np.array([sigma * params.hip_half_width, params.hip_z, 0.0])
        hip = model.addJoint(base, pin.JointModelRX(), pin.SE3(r0.T, hip_pos_local), f"{side}hip_joint")
        thigh_com = np.array([0.0, sigma * params.thigh_com_y, params.thigh_com_z])
        thigh_inertia = np.diag([params.thigh_inertia, 0.05, 0.05])
        model.appendBodyToJoint(hip, pin.Inertia(params.thigh_mass, thigh_com, thigh_inertia), pin.SE3.Identity())
        knee_pos = np.array([0.0, sigma * params.knee_y, params.knee_z])
        knee = model.addJoint(hip, pin.JointModelPZ(), pin.SE3(np.eye(3), knee_pos), f"{side}knee_joint")
        shank_com = np.array([0.0, sigma * params.shank_com_y, params.shank_com_z])
        shank_inertia = np.diag([params.shank_inertia, 0.04, 0.04])
        model.appendBodyToJoint(knee, pin.Inertia(params.shank_mass, shank_com, shank_inertia), pin.SE3.Identity())
        ankle = pin.Frame(
            f"{side}ankle", knee, 0, pin.SE3(np.eye(3), np.array([0.0, 0.0, params.ankle_z])), pin.FrameType.OP_FRAME
        )
        frames[side] = model.addFrame(ankle)
    return model, frames


def pinocchio_terms(model: pin.Model, frames: dict[str, int], q: np.ndarray, v: np.ndarray) -> dict[str, np.ndarray]:
    """Everything the closed form computes, from pinocchio's algorithms (world Y-Z rows)."""
    data = model.createData()
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    h = pin.nonLinearEffects(model, data, q, v)
    pin.forwardKinematics(model, data, q, v, np.zeros(model.nv))
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    jc, djc, pf, vf = [], [], [], []
    for side in ("l", "r"):
        fid = frames[side]
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        jc.append(J[1:3])
        acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        djc.append(acc.linear[1:3])
        pf.append(data.oMf[fid].translation[1:3])
        vf.append(pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear[1:3])
    com = pin.centerOfMass(model, data, q, v, np.zeros(model.nv))
    vcom = data.vcom[0].copy()
    acom = data.acom[0].copy()
    J_com = pin.jacobianCenterOfMass(model, data, q)
    Ag = pin.computeCentroidalMap(model, data, q)
    pin.computeCentroidalMomentum(model, data, q, v)
    dAg = pin.computeCentroidalMapTimeVariation(model, data, q, v)
    return {
        "M": M,
        "h": h,
        "Jc": np.vstack(jc),
        "Jc_dot_v": np.concatenate(djc),
        "foot_pos": np.concatenate(pf),
        "foot_vel": np.concatenate(vf),
        "com": com[1:3],
        "com_vel": vcom[1:3],
        "com_drift": acom[1:3],
        "J_com": J_com[1:3],
        "A_ang": Ag[3],
        "ang_mom": float(data.hg.angular[0]),
        "ang_mom_drift": float(dAg[3] @ v),
        "mass": float(data.mass[0]),
    }
