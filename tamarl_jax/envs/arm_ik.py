"""Host-side tip kinematics of one arm's unloaded commanded shape (MuJoCo C engine, not jit).

Scripted policies and layout checks need the section commands that put an arm's tip on a target:
the tests' scripted policy (``tests/envs/test_env.py``, ``approach_plan``) and the diagnostics of
``experiments/`` (``experiments/_ik.py``) both solve it with :class:`ArmIK`. Commands are fractions of
the arm's bend limits (the env's ``absolute`` command mode); the shape is the commanded one (every
joint at its servo target, no load), as the safety layer predicts it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .scene import SceneIndex


class ArmIK:
    """Forward kinematics and damped-least-squares IK of arm ``arm``'s tip on ``m`` / ``d``.

    Both methods leave ``d`` in the shape they evaluated last (callers check contacts there with
    ``mujoco.mj_collision``); every other arm stays at ``m.qpos0``.
    """

    def __init__(self, m: mujoco.MjModel, d: mujoco.MjData, index: SceneIndex, arm: int):
        acts = np.nonzero(index.actuator_arm == arm)[0]
        self.m, self.d, self.arm = m, d, arm
        self.cmd, self.adr = index.actuator_command[acts], index.actuator_qpos_adr[acts]
        self.gain = index.command_limit[arm, self.cmd] * index.actuator_scale[acts]
        self.site = index.tip_site_ids[arm]
        self.mask = index.command_mask[arm]
        self.num_commands = index.command_limit.shape[1]
        self._jac = np.zeros((3, m.nv))

    def fk(self, u: np.ndarray) -> np.ndarray:
        """Tip position [3] of commands ``u [C]``."""
        self.d.qpos[:] = self.m.qpos0
        self.d.qpos[self.adr] = u[self.cmd] * self.gain
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)
        return self.d.site_xpos[self.site].copy()

    def ik(self, goal: np.ndarray, u: np.ndarray, iters: int = 120) -> tuple[np.ndarray, float]:
        """(commands, tip error in m) after ``iters`` damped least-squares steps from ``u``, kept in
        [-1, 1] and zero on the arm's unused command slots."""
        c = self.num_commands
        for _ in range(iters):
            e = goal - self.fk(u)
            mujoco.mj_jacSite(self.m, self.d, self._jac, None, self.site)
            j = np.zeros((3, c))
            np.add.at(j.T, self.cmd, (self._jac[:, self.adr] * self.gain).T)
            u = np.clip(u + 0.5 * j.T @ np.linalg.solve(j @ j.T + 1e-3 * np.eye(3), e), -1, 1)
            u = u * self.mask
        return u, float(np.linalg.norm(goal - self.fk(u)))
