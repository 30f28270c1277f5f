"""Scripted experts for the ManiSkill3 tasks (privileged state, no learned weights, no planner).

Every expert is a closed-loop waypoint controller on the simulator's true poses (read from the
ManiSkill env behind :class:`~lerobot_dmpo.envs.maniskill.ManiSkillEnv`): at each step it
recomputes its target from the *current* object poses, so pushes and slips are corrected, and it
re-grasps when a grasp is lost. The strategy is drawn uniformly per episode; per-episode
randomness (via-point offsets, heights) comes from the ``rng`` given to ``reset``, so an episode is
reproducible from ``(env seed, rng seed)``.

PickCube-v1 (``pd_ee_delta_pos``), strategies ``"left"`` / ``"right"``:
    Reach the cube through a via-point 8-14 cm to the left (``"left"``) or right (``"right"``)
    of the straight line from the start TCP to the cube, descend, grasp, then carry the cube to
    the goal through a via-point 8-14 cm to the same side of the cube-to-goal line, at 6-10 cm
    above the higher end; settle at the goal until the arm is static. Left and right trajectories
    are mirror arcs, so the action distribution at the start of each leg is bimodal.

StackCube-v1 (``pd_ee_delta_pos``), strategies ``"left"`` / ``"right"``:
    Same reach-and-grasp arcs for the red cube; carry it through a via-point 8-14 cm to the chosen
    side of the red-to-green line, hover 3 cm above its resting place on the green cube, lower it
    until it sits there, open the gripper and back off upwards.

PegInsertionSide-v1 (``pd_ee_delta_pose``), strategies ``"near"`` / ``"far"``:
    Reach over the peg through a via-point 8-12 cm on the robot's side (``"near"``, smaller x) or
    the far side (``"far"``, larger x) of the straight path, turning the gripper about the vertical
    to lie across the peg; grasp it from above on its white (tail) half, far enough back that the
    wrist camera clears the box; lift; carry it through a via-point 10-14 cm to the same side,
    turning the peg to the hole's axis on the way; line it up 1.5 cm in front of the hole
    (closed loop on the true peg pose through the measured TCP-in-peg transform, with an integral
    term against the arm's sag), then push it in along the hole axis. If it jams on the rim it
    backs out and lines up again (at most 3 times).

All experts accept ``action_noise`` (std of Gaussian noise added to the arm part of the action, in
normalised units; default 0).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from .tasks import ScriptedExpert


def _np(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x, dtype=np.float64)
    return x[0] if x.ndim >= 2 and x.shape[0] == 1 else x


def ms_env(env: gym.Env):
    """The ManiSkill ``BaseEnv`` behind ``env`` (our wrapper, any gym wrapper, or the base env)."""
    e = env.unwrapped
    return getattr(e, "ms_env", e)


def _perp_xy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unit horizontal vector to the left of the direction a -> b (``+y`` if a, b are stacked)."""
    d = b[:2] - a[:2]
    n = np.linalg.norm(d)
    if n < 0.03:
        return np.array([0.0, 1.0, 0.0])
    return np.array([-d[1] / n, d[0] / n, 0.0])


ROBOT_BASE_XY = np.array([-0.615, 0.0])  # the Panda's base in all three tasks
MAX_REACH_XY = 0.72  # horizontal TCP distance from the base that stays comfortably reachable


def _reachable(p: np.ndarray) -> np.ndarray:
    """Pull a via-point horizontally towards the robot base until the arm can reach it."""
    p = np.array(p, dtype=np.float64)
    d = p[:2] - ROBOT_BASE_XY
    n = np.linalg.norm(d)
    if n > MAX_REACH_XY:
        p[:2] = ROBOT_BASE_XY + d * (MAX_REACH_XY / n)
    return p


class _ManiSkillExpert(ScriptedExpert):
    """Shared helpers: proportional moves with a speed cap, gripper, phase bookkeeping."""

    max_speed = 0.5  # normalised units per step (0.05 m)
    gain = 10.0  # 1/0.1 m: one normalised unit is 0.1 m of displacement

    def __init__(self, action_noise: float = 0.0):
        self.action_noise = float(action_noise)

    def _on_reset(self, env: gym.Env) -> None:
        self.side = 1.0 if self.strategy in ("left", "far") else -1.0
        self.phase = "start"
        self.t_phase = 0
        self.lost = 0
        self._setup(ms_env(env))

    def _setup(self, ms) -> None:  # per-task episode set-up
        pass

    def _goto(self, phase: str) -> None:
        self.phase, self.t_phase = phase, 0

    def _move(self, tcp: np.ndarray, target: np.ndarray, speed: float | None = None) -> np.ndarray:
        d = self.gain * (np.asarray(target) - tcp)
        n = np.linalg.norm(d)
        cap = self.max_speed if speed is None else speed
        return d * (cap / n) if n > cap else d

    def _noisy(self, arm: np.ndarray) -> np.ndarray:
        if self.action_noise > 0:
            arm = arm + self.rng.normal(0.0, self.action_noise, arm.shape)
        return arm

    def act(self, env: gym.Env, obs: dict[str, Any]) -> np.ndarray:
        ms = ms_env(env)
        arm, grip = self._policy(ms)
        self.t_phase += 1
        arm = self._noisy(np.asarray(arm, dtype=np.float64))
        return np.clip(np.concatenate([arm, [grip]]), -1.0, 1.0).astype(np.float32)

    def _policy(self, ms) -> tuple[np.ndarray, float]:
        raise NotImplementedError


class _PickPlaceExpert(_ManiSkillExpert):
    """Reach through a side via-point, grasp ``obj``, carry through a side via-point, place."""

    strategies = ("left", "right")
    obj_name = "cube"
    half = 0.02  # cube half size

    def _setup(self, ms) -> None:
        self.reach_off = self.rng.uniform(0.08, 0.14)
        self.carry_off = self.rng.uniform(0.08, 0.14)
        self.carry_h = self.rng.uniform(0.06, 0.10)
        tcp = _np(ms.agent.tcp.pose.p)
        obj = _np(getattr(ms, self.obj_name).pose.p)
        self.via_reach = (tcp + obj) / 2 + self.side * self.reach_off * _perp_xy(tcp, obj)
        self.via_reach[2] = obj[2] + 0.10
        self.via_reach = _reachable(self.via_reach)

    def _place_target(self, ms) -> np.ndarray:
        raise NotImplementedError

    def _policy(self, ms):
        obj_actor = getattr(ms, self.obj_name)
        tcp = _np(ms.agent.tcp.pose.p)
        obj = _np(obj_actor.pose.p)
        grasped = bool(_np(ms.agent.is_grasping(obj_actor)))
        OPEN, CLOSE = 1.0, -1.0
        if self.phase in ("lift", "carry", "place") and not grasped:
            self.lost += 1
            if self.lost > 3:  # dropped it: go back and grasp again
                self.lost = 0
                self._goto("pregrasp")
        else:
            self.lost = 0

        if self.phase == "start":
            self._goto("via_reach")
        if self.phase == "via_reach":
            if np.linalg.norm(self.via_reach - tcp) < 0.025 or self.t_phase > 20:
                self._goto("pregrasp")
            else:
                return self._move(tcp, self.via_reach), OPEN
        if self.phase == "pregrasp":
            tgt = obj + [0, 0, 0.06]
            if np.linalg.norm(tgt - tcp) < 0.01:
                self._goto("descend")
            else:
                return self._move(tcp, tgt), OPEN
        if self.phase == "descend":
            tgt = obj.copy()
            if np.linalg.norm(tgt - tcp) < 0.006 or self.t_phase > 25:
                self._goto("close")
            else:
                return self._move(tcp, tgt, 0.3), OPEN
        if self.phase == "close":
            if self.t_phase >= 5:
                self.lift_from = obj.copy()
                self._goto("lift")
            else:
                return self._move(tcp, obj), CLOSE
        place = self._place_target(ms)
        if self.phase == "lift":
            tgt = self.lift_from + [0, 0, 0.05]
            if tcp[2] > tgt[2] - 0.015:
                self.via_carry = (obj + place) / 2 + self.side * self.carry_off * _perp_xy(obj, place)
                self.via_carry[2] = max(obj[2], place[2]) + self.carry_h
                self.via_carry = _reachable(self.via_carry)
                self._goto("carry")
            else:
                return self._move(tcp, tgt), CLOSE
        offset = tcp - obj  # closed loop on the object, not the TCP
        if self.phase == "carry":
            if np.linalg.norm(self.via_carry - obj) < 0.03 or self.t_phase > 20:
                self._goto("place")
            else:
                return self._move(tcp, self.via_carry + offset), CLOSE
        return self._place(ms, tcp, obj, place, offset)

    def _place(self, ms, tcp, obj, place, offset):
        raise NotImplementedError


class PickCubeExpert(_PickPlaceExpert):
    """PickCube-v1: grasp the cube and hold it at the goal (strategies in the module docstring)."""

    def _place_target(self, ms) -> np.ndarray:
        return _np(ms.goal_site.pose.p)

    def _place(self, ms, tcp, obj, place, offset):
        speed = 0.5 if np.linalg.norm(place - obj) > 0.05 else 0.15
        return self._move(tcp, place + offset, speed), -1.0


class StackCubeExpert(_PickPlaceExpert):
    """StackCube-v1: put the red cube on the green one and let go (strategies in the module docstring)."""

    obj_name = "cubeA"

    def _place_target(self, ms) -> np.ndarray:
        return _np(ms.cubeB.pose.p) + [0, 0, 2 * self.half]

    def _policy(self, ms):
        if self.phase in ("release", "retreat"):
            tcp = _np(ms.agent.tcp.pose.p)
            if self.phase == "release":
                if self.t_phase >= 4:
                    self.retreat_to = tcp + [0, 0, 0.06]
                    self._goto("retreat")
                return np.zeros(3), 1.0
            return self._move(tcp, self.retreat_to, 0.2), 1.0
        return super()._policy(ms)

    def _place(self, ms, tcp, obj, place, offset):
        hover = place + [0, 0, 0.03]
        if self.phase == "place":  # get above the green cube first
            if np.linalg.norm((hover - obj)[:2]) < 0.005 and abs(hover[2] - obj[2]) < 0.01:
                self._goto("lower")
            else:
                return self._move(tcp, hover + offset, 0.4), -1.0
        # lower
        err = place - obj
        if (np.linalg.norm(err[:2]) < 0.006 and err[2] > -0.006) or self.t_phase > 30:
            self._goto("release")
            return np.zeros(3), 1.0
        return self._move(tcp, place + offset + [0, 0, -0.003], 0.15), -1.0


# --------------------------------------------------------------------------- rigid-body helpers
def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (log map)."""
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    if angle < 1e-6:
        return 0.5 * v
    if np.pi - angle < 1e-3:  # half turn: axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(R) + 1) / 2, 0, None))
        axis *= np.where(np.sign(v) == 0, 1, np.sign(v))
        return angle * axis / max(np.linalg.norm(axis), 1e-9)
    return angle / (2 * np.sin(angle)) * v


def _pose(p) -> tuple[np.ndarray, np.ndarray]:
    """(position, rotation matrix) of a (batched) ManiSkill ``Pose``."""
    return _np(p.p), _quat_to_mat(_np(p.q))


def _mul(a, b):
    return a[0] + a[1] @ b[0], a[1] @ b[1]


def _inv(a):
    return -a[1].T @ a[0], a[1].T


class PegInsertionSideExpert(_ManiSkillExpert):
    """PegInsertionSide-v1 on ``pd_ee_delta_pose`` (strategies in the module docstring)."""

    strategies = ("near", "far")

    def _setup(self, ms) -> None:
        # ManiSkill 3.0.1 scales the rotation action by ``rot_lower`` (= -0.1 rad): +1 turns by -0.1 rad.
        self.rot_gain = 1.0 / float(ms.agent.controller.controllers["arm"].config.rot_lower)
        half = _np(ms.peg_half_sizes)
        self.L, self.r = float(half[0]), float(half[1])
        # grasp point, from the peg centre towards its tail: far enough back that the wrist camera
        # (on the hand's head-side face) stays clear of the box when the peg is pushed in
        self.grasp_off = min(max(0.065, self.L / 2 + 0.025), self.L - 0.015)
        self.retries = 0
        self.via_off = self.rng.uniform(0.10, 0.14)
        self.via_h = self.rng.uniform(0.04, 0.08)
        tcp, peg = _pose(ms.agent.tcp.pose), _pose(ms.peg.pose)
        via = (tcp[0] + self._grasp_pose(peg, tcp)[0]) / 2 + [self.side * self.rng.uniform(0.08, 0.12), 0, 0]
        via[2] = self.rng.uniform(0.12, 0.16)
        self.via_reach = _reachable(via)

    def _goto(self, phase: str) -> None:
        super()._goto(phase)
        self.integral = np.zeros(6)

    def _act_pose(self, tcp, target, speed=None, rot_speed=1.0, ki=0.0):
        """Arm action (6,) moving the TCP pose ``tcp`` towards ``target`` (both (p, R)).

        ``ki`` > 0 adds an integral term: the arm's PD controller sags under the peg's weight, which
        leaves millimetres of steady-state error, more than the hole's 3 mm clearance allows.
        """
        dp = self._move(tcp[0], target[0], speed)
        dr = self.rot_gain * _rotvec(target[1] @ tcp[1].T)  # world-frame (root-aligned) rotation
        n = np.linalg.norm(dr)
        if n > rot_speed:
            dr *= rot_speed / n
        if ki > 0:
            self.integral = np.clip(self.integral + ki * np.concatenate([dp, dr]), -0.3, 0.3)
            return np.concatenate([dp, dr]) + self.integral
        return np.concatenate([dp, dr])

    def _grasp_pose(self, peg, tcp):
        closing = peg[1][:, 1].copy()
        closing[2] = 0.0
        closing /= np.linalg.norm(closing)
        if closing @ tcp[1][:, 1] < 0:  # the nearer of the two equivalent finger orientations
            closing = -closing
        approach = np.array([0.0, 0.0, -1.0])
        R = np.stack([np.cross(closing, approach), closing, approach], axis=1)
        p = peg[0] + peg[1] @ np.array([-self.grasp_off, 0.0, 0.0])
        p[2] = max(self.r, 0.015)
        return p, R

    def _policy(self, ms):
        tcp, peg = _pose(ms.agent.tcp.pose), _pose(ms.peg.pose)
        goal = _pose(ms.goal_pose)  # peg centre pose with its head at the hole centre
        grasped = bool(_np(ms.agent.is_grasping(ms.peg)))
        OPEN, CLOSE = 1.0, -1.0
        if self.phase in ("lift", "carry", "align", "insert") and not grasped:
            self.lost += 1
            if self.lost > 5:
                self.lost = 0
                self._goto("reach")
        else:
            self.lost = 0
        if self.phase == "start":
            self._goto("via_reach")

        if self.phase in ("via_reach", "reach", "descend", "close"):
            gp = self._grasp_pose(peg, tcp)
            if self.phase == "via_reach":
                if np.linalg.norm(self.via_reach - tcp[0]) < 0.025 or self.t_phase > 20:
                    self._goto("reach")
                else:
                    return self._act_pose(tcp, (self.via_reach, gp[1])), OPEN
            if self.phase == "reach":
                tgt = (gp[0] + [0, 0, 0.08], gp[1])
                ang = np.linalg.norm(_rotvec(gp[1] @ tcp[1].T))
                if (np.linalg.norm(tgt[0] - tcp[0]) < 0.01 and ang < 0.05) or self.t_phase > 40:
                    self._goto("descend")
                else:
                    return self._act_pose(tcp, tgt), OPEN
            if self.phase == "descend":
                if np.linalg.norm(gp[0] - tcp[0]) < 0.005 or self.t_phase > 25:
                    self._goto("close")
                else:
                    return self._act_pose(tcp, gp, 0.3), OPEN
            if self.t_phase >= 6:
                self.lift_to = tcp[0] + [0, 0, 0.08]
                self._goto("lift")
            else:
                return np.zeros(6), CLOSE

        grip = _mul(_inv(peg), tcp)  # measured grasp transform: TCP in the peg frame
        # pre-insertion: peg on the hole axis, its head 1.5 cm in front of the box face (at -L)
        pre = _mul(goal, (np.array([-(self.L + 0.015), 0.0, 0.0]), np.eye(3)))
        if self.phase == "lift":
            if tcp[0][2] > self.lift_to[2] - 0.015 or self.t_phase > 15:
                via = (peg[0] + pre[0]) / 2 + [self.side * self.via_off, 0.0, 0.0]
                via[2] = max(peg[0][2], pre[0][2]) + self.via_h
                self.via = _reachable(via)
                self._goto("carry")
            else:
                return self._act_pose(tcp, (self.lift_to, tcp[1])), CLOSE
        if self.phase == "carry":
            if np.linalg.norm(self.via - peg[0]) < 0.02 or self.t_phase > 25:
                self._goto("align")
            else:
                return self._act_pose(tcp, _mul((self.via, goal[1]), grip)), CLOSE
        # peg pose error expressed in the pre-insertion (hole-axis) frame
        if self.phase == "align":
            err = _mul(_inv(pre), peg)
            head = err[0] + err[1] @ [self.L, 0, 0] - [self.L, 0, 0]
            lateral = max(np.linalg.norm(err[0][1:]), np.linalg.norm(head[1:]))
            if (lateral < 0.0015 and abs(err[0][0]) < 0.005) or self.t_phase > 40:
                self.progress = []
                self._goto("insert")
            else:
                speed = 0.5 if np.linalg.norm(err[0]) > 0.03 else 0.15
                return self._act_pose(tcp, _mul(pre, grip), speed, 0.5, ki=0.3), CLOSE
        # insert: advance along the hole axis, keep correcting the lateral offset and the angle
        x = _mul(_inv(goal), peg)[0][0]
        self.progress.append(x)
        if len(self.progress) > 8 and x - self.progress[-9] < 0.002 and self.retries < 3:
            self.retries += 1  # jammed on the rim: back out and line up again
            self._goto("align")
            return self._act_pose(tcp, _mul(pre, grip), 0.15, 0.5), CLOSE
        tgt = _mul(goal, (np.array([min(x + 0.01, 0.02), 0.0, 0.0]), np.eye(3)))
        return self._act_pose(tcp, _mul(tgt, grip), 0.08, 0.3, ki=0.3), CLOSE


EXPERTS: dict[str, type[ScriptedExpert]] = {
    "PickCube-v1": PickCubeExpert,
    "StackCube-v1": StackCubeExpert,
    "PegInsertionSide-v1": PegInsertionSideExpert,
}
