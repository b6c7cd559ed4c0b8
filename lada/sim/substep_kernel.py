"""The compiled control loop of :class:`lada.sim.substep.CompiledSubsteps` (issue 42): a control
step's substeps (``mj_step1``, robosuite's OSC arithmetic, ``mj_step2``) in one numba function,
MuJoCo's C functions called through their addresses in the library the bindings loaded.

Kept apart from :mod:`lada.sim.substep` so that module stays the readable, pure-numpy statement of
the arithmetic; this one is its compiled form (``tests/test_substep_compiled.py`` holds the two,
and robosuite's ``env.step``, bit for bit equal).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

# ---------------------------------------------------------------------------------------------
# The compiled substeps: the loop of mj_step1, the control above, mj_step2 in one numba function
# ---------------------------------------------------------------------------------------------
#
# Why numba: robosuite's own OSC kernels (``opspace_matrices``, ``orientation_error``,
# ``nullspace_torques``) are numba functions; called from a numba function they are the same
# compiled arithmetic, and their three pseudo-inverses (LAPACK SVDs) are most of a substep's
# arithmetic. A C extension or MuJoCo's own ``mju_*`` functions would have to replace numba's
# pinv (gesdd + its cut-off and scaling) with other arithmetic, which is not bit for bit, and a C
# extension needs a compiler at install time. Per-call overhead is what cost the time, so the
# whole loop of a control step's later substeps runs in one call, MuJoCo's ``mj_step1`` /
# ``mj_step2`` / ``mj_jacSite`` / ``mj_fullM`` called through their C addresses.

def _mujoco_library() -> Any:
    """ctypes handle of the libmujoco that the ``mujoco`` bindings loaded (the same file, so the
    dynamic loader returns the same instance), or None where it cannot be found."""
    import ctypes
    import glob
    import os

    here = os.path.dirname(mujoco.__file__)
    names = sorted(glob.glob(os.path.join(here, f"libmujoco.so.{mujoco.__version__}"))
                   + glob.glob(os.path.join(here, "libmujoco*.dylib")) + glob.glob(os.path.join(here, "mujoco.dll")))
    if not names:
        return None
    try:
        return ctypes.CDLL(names[0])
    except OSError:
        return None


_FUNCTIONS: Any = False          # False: not looked up yet; None: unavailable; else the addresses


def mujoco_functions() -> np.ndarray | None:
    """(5,) int64: the C addresses of mj_step1, mj_step2, mj_jacSite, mj_fullM, mj_forwardSkip
    (None without numba or without the library file)."""
    global _FUNCTIONS
    if _FUNCTIONS is False:
        _FUNCTIONS = None
        lib = _mujoco_library() if _HAVE_NUMBA else None
        if lib is not None:
            import ctypes

            _FUNCTIONS = np.array([ctypes.cast(getattr(lib, n), ctypes.c_void_p).value
                                   for n in ("mj_step1", "mj_step2", "mj_jacSite", "mj_fullM", "mj_forwardSkip")],
                                  dtype=np.int64)
    return _FUNCTIONS


try:        # robosuite depends on numba; without it (or with robosuite's numba turned off) the Python path runs
    import numba
    from llvmlite import ir
    from numba.core import types as _nt
    from numba.core.registry import CPUDispatcher
    from numba.extending import intrinsic
    from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

    _HAVE_NUMBA = all(isinstance(f, CPUDispatcher) for f in (nullspace_torques, opspace_matrices, orientation_error))
except ImportError:
    _HAVE_NUMBA = False


def compiled_available() -> bool:
    """Whether the compiled substeps can run: numba, robosuite's numba kernels and MuJoCo's library
    file. The kernels compile on first use and are cached on disk (``cache=True``; no address is
    baked in, they are arguments), so a later process loads them instead of compiling again."""
    return _HAVE_NUMBA and mujoco_functions() is not None


_VEL_STAGE = int(mujoco.mjtStage.mjSTAGE_VEL)

if _HAVE_NUMBA:
    _i8p = ir.IntType(8).as_pointer()

    def _void_call(builder, fn, llargs, kinds):
        """Call the void C function at address ``fn`` (a 64-bit int) with ``llargs``: "p" a pointer
        given as a 64-bit int, "i" a C int given as a 64-bit int."""
        lltypes = [_i8p if k == "p" else ir.IntType(32) for k in kinds]
        target = builder.inttoptr(fn, ir.FunctionType(ir.VoidType(), lltypes).as_pointer())
        builder.call(target, [builder.inttoptr(v, t) if k == "p" else builder.trunc(v, t)
                              for v, t, k in zip(llargs, lltypes, kinds)])

    @intrinsic
    def _call_md(typingctx, fn, m, d):
        """mj_step1 / mj_step2 (const mjModel*, mjData*)."""
        def codegen(context, builder, signature, args):
            _void_call(builder, args[0], args[1:], "pp")
            return context.get_dummy_value()
        return _nt.void(fn, m, d), codegen

    @intrinsic
    def _call_skip(typingctx, fn, m, d, skipstage, skipsensor):
        """mj_forwardSkip (const mjModel*, mjData*, int skipstage, int skipsensor)."""
        def codegen(context, builder, signature, args):
            _void_call(builder, args[0], args[1:], "ppii")
            return context.get_dummy_value()
        return _nt.void(fn, m, d, skipstage, skipsensor), codegen

    @intrinsic
    def _call_jac(typingctx, fn, m, d, jacp, jacr, site):
        """mj_jacSite (const mjModel*, const mjData*, mjtNum* jacp, mjtNum* jacr, int site)."""
        def codegen(context, builder, signature, args):
            _void_call(builder, args[0], args[1:], "ppppi")
            return context.get_dummy_value()
        return _nt.void(fn, m, d, jacp, jacr, site), codegen

    @intrinsic
    def _call_fullm(typingctx, fn, m, dst, qm):
        """mj_fullM (const mjModel*, mjtNum* dst, const mjtNum* M)."""
        def codegen(context, builder, signature, args):
            _void_call(builder, args[0], args[1:], "ppp")
            return context.get_dummy_value()
        return _nt.void(fn, m, dst, qm), codegen

    @numba.njit(cache=True)
    def _gather(fns, m, d, sid, site_xpos, site_xmat, qpos, qvel, qM, jacp, jacr, full_m, qp, qv):
        """``OperationalSpaceController.update`` of a forwarded state: the end effector's pose and
        velocities, the arm's joints, Jacobians and mass matrix."""
        ee_pos = site_xpos[sid].copy()
        ee_ori_mat = site_xmat[sid].reshape((3, 3)).copy()
        # robosuite takes each Jacobian twice (once more inside get_site_xvel*): the same values
        _call_jac(fns[2], m, d, jacp.ctypes.data, jacr.ctypes.data, sid)
        ee_pos_vel = np.dot(jacp, qvel)
        ee_ori_vel = np.dot(jacr, qvel)
        joint_pos = qpos[qp]
        joint_vel = qvel[qv]
        # numpy's gathers ``jacp[:, qv]`` and ``full_m[qv, :][:, qv]`` (and ``np.vstack`` of the
        # former) come out Fortran-ordered, so robosuite's kernels run their Fortran-layout
        # specialisations and ``np.dot(J_full.T, ...)`` a C-ordered matrix. OpenBLAS sums in
        # another order for the other layout (results 1 ulp apart), so these are built the same way.
        k = qv.shape[0]
        J_pos, J_ori, J_full = np.empty((k, 3)).T, np.empty((k, 3)).T, np.empty((k, 6)).T
        for j in range(k):
            for r in range(3):
                J_pos[r, j] = jacp[r, qv[j]]
                J_ori[r, j] = jacr[r, qv[j]]
                J_full[r, j] = J_pos[r, j]
                J_full[r + 3, j] = J_ori[r, j]
        _call_fullm(fns[3], m, full_m.ctypes.data, qM.ctypes.data)
        mass_matrix = np.empty((k, k)).T
        for j in range(k):
            for r in range(k):
                mass_matrix[r, j] = full_m[qv[r], qv[j]]
        return ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, J_pos, J_ori, J_full, mass_matrix

    @numba.njit(cache=True)
    def _osc(ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, J_pos, J_ori, J_full, mass_matrix,
             bias, goal_pos, goal_ori, kp, kd, initial_joint, uncoupling):
        """``OperationalSpaceController.run_controller`` without interpolators: the torques."""
        ori_error = orientation_error(goal_ori, ee_ori_mat)
        desired_force = np.multiply(goal_pos - ee_pos, kp[0:3]) + np.multiply(-ee_pos_vel, kd[0:3])
        desired_torque = np.multiply(ori_error, kp[3:6]) + np.multiply(-ee_ori_vel, kd[3:6])
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = opspace_matrices(mass_matrix, J_full, J_pos, J_ori)
        if uncoupling:              # robosuite's OSC_POSE default (uncouple_pos_ori)
            decoupled_wrench = np.concatenate((np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)))
        else:
            decoupled_wrench = np.dot(lambda_full, np.concatenate((desired_force, desired_torque)))
        torques = np.dot(J_full.T, decoupled_wrench) + bias
        torques += nullspace_torques(mass_matrix, nullspace_matrix, initial_joint, joint_pos, joint_vel)
        return torques

    @numba.njit(cache=True)
    def _actuate(torques, torque_low, torque_high, panda_step, grip_sign, current_action, grip_bias, grip_weight,
                 ctrl, arm, grip):
        """``SingleArm.control`` after ``run_controller``: the torques clipped to the actuators'
        ranges, ``PandaGripper.format_action`` (its command moves by ``speed`` towards the sign of
        the action), the controls written -> (clipped torques, the gripper's new command)."""
        # np.clip(x, lo, hi) is maximum then minimum (equal for the finite values here)
        clipped = np.minimum(np.maximum(torques, torque_low), torque_high)
        command = np.minimum(np.maximum(current_action + panda_step * grip_sign, -1.0), 1.0)
        for k in range(grip.shape[0]):
            ctrl[grip[k]] = grip_bias[k] + grip_weight[k] * command[k]
        for k in range(arm.shape[0]):
            ctrl[arm[k]] = clipped[k]
        return clipped, command

    @numba.njit(cache=True)
    def _compiled_update(fns, m, d, sid, site_xpos, site_xmat, qpos, qvel, qM, jacp, jacr, full_m, qp, qv):
        return _gather(fns, m, d, sid, site_xpos, site_xmat, qpos, qvel, qM, jacp, jacr, full_m, qp, qv)

    @numba.njit(cache=True)
    def _compiled_begin(fns, m, d, sid, site_xpos, site_xmat, qpos, qvel, qM, jacp, jacr, full_m, qp, qv, vel_stage):
        """A policy step's first substep up to its control: ``mj_step1`` (position and velocity
        stages), the acceleration stage with the controls still in ``ctrl`` (``mj_forwardSkip``
        past the velocity stage: robosuite's forward before the controller, whose acceleration-
        stage sensors the robot's force-torque history reads), then ``update``'s quantities."""
        _call_md(fns[0], m, d)
        _call_skip(fns[4], m, d, vel_stage, 0)
        return _gather(fns, m, d, sid, site_xpos, site_xmat, qpos, qvel, qM, jacp, jacr, full_m, qp, qv)

    @numba.njit(cache=True)
    def _compiled_control(ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, J_pos, J_ori, J_full,
                          mass_matrix, bias, goal_pos, goal_ori, kp, kd, initial_joint, uncoupling, torque_low,
                          torque_high, panda_step, grip_sign, current_action, grip_bias, grip_weight, ctrl, arm, grip):
        """A policy step's control from the controller's quantities (robosuite's ``run_controller``
        reads those that ``update`` left, which after a reset may predate the state)."""
        torques = _osc(ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, J_pos, J_ori, J_full,
                       mass_matrix, bias, goal_pos, goal_ori, kp, kd, initial_joint, uncoupling)
        clipped, command = _actuate(torques, torque_low, torque_high, panda_step, grip_sign, current_action,
                                    grip_bias, grip_weight, ctrl, arm, grip)
        return torques, clipped, command

    @numba.njit(cache=True)
    def _compiled_substeps(n, finish_first, fns, m, d, sid, site_xpos, site_xmat, qpos, qvel, qM, qfrc_bias, jacp,
                           jacr, full_m, qp, qv, goal_pos, goal_ori, kp, kd, initial_joint, uncoupling, torque_low,
                           torque_high, panda_step, grip_sign, current_action, grip_bias, grip_weight, ctrl, arm,
                           grip):
        """``mj_step2`` of the policy step's substep if ``finish_first``, then ``n`` (>= 1)
        substeps that are not a policy step: ``mj_step1``, update, control, ``mj_step2`` -> the
        last substep's controller quantities, torques, clipped torques and gripper command (what
        robosuite leaves in the controller's and robot's attributes)."""
        if finish_first:
            _call_md(fns[1], m, d)
        command = current_action
        for i in range(n):
            _call_md(fns[0], m, d)
            state = _gather(fns, m, d, sid, site_xpos, site_xmat, qpos, qvel, qM, jacp, jacr, full_m, qp, qv)
            ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, J_pos, J_ori, J_full, mass_matrix = state
            torques = _osc(ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, J_pos, J_ori, J_full,
                           mass_matrix, qfrc_bias[qv], goal_pos, goal_ori, kp, kd, initial_joint, uncoupling)
            clipped, command = _actuate(torques, torque_low, torque_high, panda_step, grip_sign, command, grip_bias,
                                        grip_weight, ctrl, arm, grip)
            _call_md(fns[1], m, d)
            if i == n - 1:
                return (ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, J_pos, J_ori, J_full,
                        mass_matrix, torques, clipped, command)
        raise ValueError("n must be at least 1")
