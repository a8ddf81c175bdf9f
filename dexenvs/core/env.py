"""DexEnv: the one Gymnasium environment class every dexenvs task runs in."""

from __future__ import annotations

import os
import sys
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from dexenvs.core.placement import solve_site_pose
from dexenvs.core.randomization import RandomizationConfig, Randomizer
from dexenvs.core.task import StepEval, Task
from dexenvs.scene.hand import HAND_PREFIX, KEYPOINT_SITES, TOUCH_SENSORS
from dexenvs.scene.mounts import ARMS, HAND_JOINT_VELOCITY_LIMIT, MountInfo, attach_robot
from dexenvs.scene.world import CAMERAS, new_world

ACTION_MODES = ("joint_pos", "joint_delta", "keypoints")
EXECUTORS = ("ik", "window")
REWARD_TYPES = ("dense", "sparse")
RENDER_MODES = (None, "rgb_array", "human")
# MuJoCo resets the state itself when one of these fires; we report it as a divergence.
_DIVERGENCE_WARNINGS = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS,
                                         mujoco.mjtWarning.mjWARN_BADQVEL,
                                         mujoco.mjtWarning.mjWARN_BADQACC)]
_HOME_CACHE: dict[tuple, np.ndarray] = {}
#: Arm joint commands are limited to the home posture +- this (rad).
ARM_COMMAND_WINDOW = 0.75


def _choice(name: str, value: Any, valid: tuple) -> Any:
    if value not in valid:
        shown = ", ".join(repr(v) for v in valid)
        raise ValueError(f"{name}={value!r} is not valid; choose one of: {shown}")
    return value


def _has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class DexEnv(gym.Env):
    """A Shadow-hand manipulation environment: a :class:`~dexenvs.core.task.Task` in a scene.

    Made through ``gym.make("dexenvs/<Task>-v0", **kwargs)``. Keyword arguments (all ids):

    * ``action_mode``: ``"joint_pos"`` (default; the action in [-1, 1] maps linearly onto each
      driven actuator's control range) or ``"joint_delta"`` (the action moves each target by at
      most ``velocity_limit * control_dt`` per step) or ``"keypoints"`` (Cartesian palm and
      fingertip targets through the execution layer; see ``dexenvs.control``). On the UR arms,
      joint commands are limited to the home posture +-0.75 rad (``ARM_COMMAND_WINDOW``); the
      joint limits themselves are the real ones.
    * ``reward_type``: ``"dense"`` (sum of the task's named terms, see ``info["reward_terms"]``)
      or ``"sparse"`` (0 on success, -1 otherwise).
    * ``goal_env``: ``True`` gives the GoalEnv Dict observation (``observation``,
      ``achieved_goal``, ``desired_goal``) and a batched ``compute_reward``; the reward is then a
      function of the two goals only, and equals ``compute_reward(achieved, desired, info)``.
    * ``mount``: ``"fixed"``, ``"floating"``, ``"ur5e"`` or ``"ur10e"`` where the task allows.
    * ``randomize``: ``False`` (default), ``True`` or a dict/``RandomizationConfig`` of ranges.
    * ``touch``: append the five fingertip touch sensor readings (N) to the observation.
    * ``render_mode`` (``None``, ``"rgb_array"``, ``"human"``), ``width``, ``height``,
      ``camera`` (one of ``front``, ``side``, ``top``).

    Timing: physics step ``0.002`` s, 20 physics steps per control step (25 Hz).

    Flat observation (float32): ``[robot qpos (n_r), robot qvel (n_r), actuator targets
    normalized to [-1, 1] (n_u), task block, desired goal, touch (5, optional)]`` where the
    robot joints are the mount's joints followed by the hand's 24. ``env.obs_layout`` gives the
    slice of each block. With ``goal_env=True`` the desired goal moves to its own key.

    ``info`` always has ``is_success``, ``failed``, ``reward_terms``, ``sim_unstable`` and the
    task metrics.

    Episodes end only at the time limit (``truncated``) or when the simulation diverges; a failed
    task (the object fell off the table, ...) sets ``info["failed"]`` but does not terminate.
    Ending early on failure would reward failing: every dense reward here is negative per step,
    so an agent could cut its losses by dropping the object (PPO learnt exactly that on
    CubeGrasp-v1, ending episodes at step ~29 with the cube on the floor).
    """

    n_substeps = 20
    timestep = 0.002

    @property
    def metadata(self) -> dict[str, Any]:  # type: ignore[override]
        """Render modes: ``human`` is listed only where a display exists, so that Gymnasium's
        checker (which tries every listed mode) passes headless. Being a property, it also keeps
        ``gym.make`` from swapping ``render_mode="human"`` for its pygame wrapper: asking for
        ``human`` without a display raises a clear error instead."""
        modes = ["rgb_array", *(["human"] if _has_display() else [])]
        return {"render_modes": modes, "render_fps": round(1.0 / (self.timestep *
                                                                  self.n_substeps))}

    def __init__(self, task: Task | str = "cube_grasp", *, action_mode: str = "joint_pos",
                 reward_type: str = "dense", goal_env: bool = False, mount: str | None = None,
                 randomize: Any = False, touch: bool = False, render_mode: str | None = None,
                 width: int = 480, height: int = 360, camera: str = "front",
                 executor: str = "ik", keypoints: str = "default",
                 palm_orientation: bool = False, solver: str | None = None,
                 task_kwargs: dict | None = None) -> None:
        super().__init__()
        if isinstance(task, str):
            from dexenvs.tasks import make_task

            task = make_task(task, **(task_kwargs or {}))
        elif task_kwargs:
            raise ValueError("task_kwargs is only used when task is given by name")
        self.task = task
        self._init_kwargs = dict(action_mode=action_mode, reward_type=reward_type,
                                 goal_env=goal_env, mount=mount, randomize=randomize,
                                 touch=touch, render_mode=render_mode, width=width,
                                 height=height, camera=camera)
        self.action_mode = _choice("action_mode", action_mode, ACTION_MODES)
        self.executor_name = _choice("executor", executor, EXECUTORS)
        self.palm_orientation = bool(_choice("palm_orientation", palm_orientation,
                                             (True, False)))
        self.reward_type = _choice("reward_type", reward_type, REWARD_TYPES)
        self.goal_env = bool(_choice("goal_env", goal_env, (True, False)))
        self.touch = bool(_choice("touch", touch, (True, False)))
        mount = task.default_mount if mount is None else mount
        self.mount = _choice(f"mount (for {type(task).__name__})", mount, task.allowed_mounts)
        self.render_mode = _choice("render_mode", render_mode, RENDER_MODES)
        self.camera = _choice("camera", camera, CAMERAS)
        for name, value in (("width", width), ("height", height)):
            if not isinstance(value, int | np.integer) or not 16 <= value <= 4096:
                raise ValueError(f"{name} must be an int in [16, 4096], got {value!r}")
        self.width, self.height = int(width), int(height)
        if render_mode == "human" and not _has_display():
            raise RuntimeError(
                "render_mode='human' needs a display, and none was found (DISPLAY is unset). "
                "Use render_mode='rgb_array' (with MUJOCO_GL=egl for offscreen rendering).")
        self.randomization = RandomizationConfig.from_arg(randomize)
        if self.goal_env:
            # Only a goal env has compute_reward: SB3 and others take its presence to mean
            # "GoalEnv with a Dict observation".
            self.compute_reward = self._compute_goal_reward

        # ---- compile the scene once ----
        spec = new_world(type(task).__name__)
        self.palm_home = task.palm_pose(self.mount)
        arm_base = task.arm_base(self.mount) if self.mount in ("ur5e", "ur10e") else None
        self.mount_info: MountInfo = attach_robot(spec, self.mount, self.palm_home, arm_base)
        task.build(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.control_dt = self.timestep * self.n_substeps
        self.model.opt.timestep = self.timestep
        self._index_model()
        task.bind(self)
        self._compute_home()
        self._randomizer = None
        if self.randomization is not None:
            m = self.model
            self._randomizer = Randomizer(
                m, self.randomization,
                np.array([m.geom(g).id for g in task.object_geoms], dtype=int),
                np.array([m.body(b).id for b in task.object_bodies], dtype=int),
                self.robot_dofadr, np.arange(m.nu))

        # ---- spaces ----
        self.executor = None
        n_act = len(self.active_actuators)
        if self.action_mode == "keypoints":
            self.executor = self._make_executor(executor, keypoints, solver)
            n_act = 3 * len(self.executor.keypoints) + 3 * self.executor.orientation
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self._reset_state()
        obs = self._observation()
        self.observation_space = self._space_like(obs)
        self._renderer: mujoco.Renderer | None = None
        self._viewer = None

    def _make_executor(self, executor: str, keypoints: str, solver: str | None):
        from dexenvs.control.keypoints import KEYPOINT_SETS

        _choice("keypoints", keypoints, tuple(KEYPOINT_SETS))
        if executor == "ik":
            from dexenvs.control.ik import SOLVERS, IKExecutor

            solver = _choice("solver", solver or "daqp", SOLVERS)
            return IKExecutor(self, keypoints, solver, orientation=self.palm_orientation)
        from dexenvs.control.window import SOLVERS, WindowExecutor

        solver = _choice("solver", solver or "clarabel", SOLVERS)
        return WindowExecutor(self, keypoints, solver, orientation=self.palm_orientation)

    # ------------------------------------------------------------------ model bookkeeping
    def _index_model(self) -> None:
        m = self.model
        mount_joints = list(self.mount_info.joints)
        hand_joints = [m.joint(i).name for i in range(m.njnt)
                       if m.joint(i).name.startswith(HAND_PREFIX)]
        self.robot_joints = tuple(mount_joints + hand_joints)
        jids = np.array([m.joint(j).id for j in self.robot_joints])
        self.robot_qadr = m.jnt_qposadr[jids].copy()
        self.robot_dofadr = m.jnt_dofadr[jids].copy()
        vel = dict(zip(mount_joints, self.mount_info.velocity_limits, strict=True))
        self.robot_velocity_limits = np.array(
            [vel.get(j, HAND_JOINT_VELOCITY_LIMIT) for j in self.robot_joints])
        self.robot_joint_range = m.jnt_range[jids].copy()

        self.actuator_names = tuple(m.actuator(i).name for i in range(m.nu))
        act_joint = m.actuator_trnid[:, 0]
        joint_vel = dict(zip(jids.tolist(), self.robot_velocity_limits, strict=True))
        self.actuator_velocity_limits = np.array([joint_vel[int(j)] for j in act_joint])
        if self.task.active_actuators is None:
            active = list(range(m.nu))
        else:
            wanted = set(self.task.active_actuators)
            names = [n[len(HAND_PREFIX):] if n.startswith(HAND_PREFIX) else n
                     for n in self.actuator_names]
            active = [i for i, n in enumerate(names)
                      if n in wanted or self.actuator_names[i] in self.mount_info.joints]
            missing = wanted - {names[i] for i in active}
            if missing:
                raise ValueError(f"task names unknown actuators {sorted(missing)}")
        self.active_actuators = np.array(active, dtype=int)
        self._delta_max = self.actuator_velocity_limits[self.active_actuators] * self.control_dt
        self.keypoint_sites = {k: m.site(s).id for k, s in KEYPOINT_SITES.items()}
        self.palm_site = self.keypoint_sites["palm"]
        self._touch_adr = np.array([m.sensor_adr[m.sensor(s).id] for s in TOUCH_SENSORS])
        joint_of_act = [m.joint(int(j)).name for j in act_joint]
        self._mount_act = np.array([joint_of_act.index(j) for j in mount_joints], dtype=int)

    def _compute_home(self) -> None:
        """Home joint values: the task's hand pose and the mount joints that put the palm at
        the task's nominal palm pose."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        home = np.zeros(len(self.robot_joints))
        hand = self.task.hand_home()
        for i, name in enumerate(self.robot_joints):
            short = name[len(HAND_PREFIX):] if name.startswith(HAND_PREFIX) else None
            if short is not None and short in hand:
                home[i] = hand[short]
        home = np.clip(home, self.robot_joint_range[:, 0], self.robot_joint_range[:, 1])
        d.qpos[self.robot_qadr] = home
        n_mount = len(self.mount_info.joints)
        if n_mount:
            home[:n_mount] = self._solve_home(home)
        self.robot_home = home
        ctrl = np.zeros(m.nu)
        act_joint = m.actuator_trnid[:, 0]
        qpos_of_joint = dict(zip([m.joint(j).id for j in self.robot_joints], home, strict=True))
        for a in range(m.nu):
            ctrl[a] = qpos_of_joint[int(act_joint[a])]
        # coupled distal joints (J0) have no actuator: the J1 actuator drives the pair
        if self.mount in ARMS:
            # An arm's joints may turn +-2 pi, a range in which [-1, 1] actions would swing the
            # arm through the table; its commands are limited to a window around the home
            # posture instead (the joint limits stay the real ones).
            rng = m.actuator_ctrlrange[self._mount_act]
            rng[:, 0] = np.maximum(rng[:, 0], ctrl[self._mount_act] - ARM_COMMAND_WINDOW)
            rng[:, 1] = np.minimum(rng[:, 1], ctrl[self._mount_act] + ARM_COMMAND_WINDOW)
            m.actuator_ctrlrange[self._mount_act] = rng
        self.ctrl_low = m.actuator_ctrlrange[:, 0].copy()
        self.ctrl_high = m.actuator_ctrlrange[:, 1].copy()
        self._act_low = self.ctrl_low[self.active_actuators]
        self._act_span = self.ctrl_high[self.active_actuators] - self._act_low
        self._ctrl_mid = 0.5 * (self.ctrl_low + self.ctrl_high)
        self._ctrl_half = 0.5 * (self.ctrl_high - self.ctrl_low)
        self.ctrl_home = np.clip(ctrl, self.ctrl_low, self.ctrl_high)

    def _solve_home(self, home: np.ndarray) -> np.ndarray:
        """Mount joint values that put the palm at the task's palm pose: the first seed (in the
        mount's order of preference) whose solution converges with the robot touching nothing
        and clear above the table (every robot link's frame and geom centre above the table
        top: MuJoCo reports no contact for a capsule that passes right through the thin table
        slab, so contacts alone let an elbow-down posture through). Cached per scene, so only
        the first env of a kind pays for the search."""
        key = (type(self.task).__name__, self.mount, self.palm_home,
               tuple(np.round(home, 6)), self.model.nq, self.model.ngeom)
        if key in _HOME_CACHE:
            return _HOME_CACHE[key]
        m, d = self.model, self.data
        n_mount = len(self.mount_info.joints)
        target_mat = self.palm_home.rotation() @ self._palm_site_offset()
        robot_bodies = np.array([m.jnt_bodyid[m.joint(j).id] for j in self.robot_joints])
        robot_geoms = set(np.flatnonzero(np.isin(m.geom_bodyid, robot_bodies)).tolist())
        best, best_res = None, np.inf
        for seed in self.mount_info.seeds:
            q, res = solve_site_pose(m, d, self.palm_site, self.robot_qadr[:n_mount],
                                     self.robot_dofadr[:n_mount], np.array(self.palm_home.pos),
                                     target_mat, np.array(seed), iters=200)
            if res < best_res:
                best, best_res = q, res
            if res < 1e-5:
                # the same posture with every hinge angle in (-pi, pi]: keeps the joints far
                # from the +-2 pi limits of the UR arms
                hinge = m.jnt_type[m.dof_jntid[self.robot_dofadr[:n_mount]]] == int(
                    mujoco.mjtJoint.mjJNT_HINGE)
                q = np.where(hinge, (q + np.pi) % (2 * np.pi) - np.pi, q)
                d.qpos[self.robot_qadr[:n_mount]] = q
                mujoco.mj_forward(m, d)
                touching = any(int(g1) in robot_geoms or int(g2) in robot_geoms
                               for g1, g2 in d.contact.geom[:d.ncon])
                if not touching and self._above_table(robot_bodies, robot_geoms):
                    best = q
                    break
        else:
            if best_res > 1e-3:
                raise RuntimeError(f"mount {self.mount!r} cannot reach the task's palm pose "
                                   f"(residual {best_res:.3g})")
        _HOME_CACHE[key] = best
        return best

    def _above_table(self, bodies: np.ndarray, geoms: set[int]) -> bool:
        """Whether every robot body frame (but the arm's base, which stands on the table) and
        every robot geom centre lies above the table top, where the table is below them."""
        from dexenvs.scene.world import TABLE_TOP

        m, d = self.model, self.data
        table = m.geom("table_top").id
        half = m.geom_size[table, :2]
        centre = d.geom_xpos[table, :2]

        def over_table(p) -> bool:
            return bool(np.all(np.abs(p[:2] - centre) <= half))

        base = {m.body(n).id for n in (f"{self.mount}/base", f"{self.mount}/shoulder_link")
                if self.mount in ARMS}
        for b in set(bodies.tolist()) - base:
            p = d.xpos[b]
            if over_table(p) and p[2] < TABLE_TOP:
                return False
        for g in geoms:
            p = d.geom_xpos[g]
            if m.geom_bodyid[g] not in base and over_table(p) and p[2] < TABLE_TOP:
                return False
        return True

    def _palm_site_offset(self) -> np.ndarray:
        from dexenvs.scene.hand import palm_in_mount

        return palm_in_mount()[1]

    def place_palm(self, pos, rotation: np.ndarray | None = None) -> float:
        """Move the mount (arm or floating joints) so the palm site is at ``pos`` (and rotation,
        default the task's home palm rotation); sets the joint targets too. Returns the residual.
        Only for mounts with joints."""
        n_mount = len(self.mount_info.joints)
        if n_mount == 0:
            raise ValueError("place_palm needs a mount with joints (floating, ur5e or ur10e)")
        rot = self.palm_home.rotation() if rotation is None else rotation
        q, res = solve_site_pose(self.model, self.data, self.palm_site,
                                 self.robot_qadr[:n_mount], self.robot_dofadr[:n_mount],
                                 np.asarray(pos, dtype=float), rot @ self._palm_site_offset(),
                                 self.robot_home[:n_mount], iters=100)
        self.data.qpos[self.robot_qadr[:n_mount]] = q
        self.data.ctrl[self._mount_act] = np.clip(q, self.ctrl_low[self._mount_act],
                                                  self.ctrl_high[self._mount_act])
        return res

    # ------------------------------------------------------------------ helpers for tasks
    def body_id(self, name: str) -> int:
        return self.model.body(name).id

    def geom_id(self, name: str) -> int:
        return self.model.geom(name).id

    def in_contact(self, geom_a: int, geom_b: int) -> bool:
        """Whether geoms ``geom_a`` and ``geom_b`` (ids) touch now."""
        if self.data.ncon == 0:
            return False
        pairs = self.data.contact.geom
        g1, g2 = pairs[:, 0], pairs[:, 1]
        return bool((((g1 == geom_a) & (g2 == geom_b)) | ((g1 == geom_b) & (g2 == geom_a))).any())

    @property
    def robot_geoms(self) -> np.ndarray:
        """Boolean mask over geoms: those on the robot (mount and hand)."""
        if getattr(self, "_robot_geom_mask", None) is None:
            m = self.model
            roots = {int(m.body_rootid[m.jnt_bodyid[m.joint(j).id]]) for j in self.robot_joints}
            if not roots:  # fixed mount: the forearm's own root
                roots = {int(m.body_rootid[m.body("rh_hand_mount").id])}
            self._robot_geom_mask = np.isin(m.body_rootid[m.geom_bodyid], list(roots))
        return self._robot_geom_mask

    def robot_contacts(self) -> list[tuple[str, str]]:
        """Names of the geom pairs in contact now that involve the robot."""
        m, d = self.model, self.data
        mask = self.robot_geoms
        return [(m.geom(int(a)).name, m.geom(int(b)).name) for a, b in d.contact.geom[:d.ncon]
                if mask[a] or mask[b]]

    def sensor_adr(self, name: str) -> int:
        """Address of a sensor's first value in ``data.sensordata``."""
        return int(self.model.sensor_adr[self.model.sensor(name).id])

    @property
    def robot_qpos(self) -> np.ndarray:
        return self.data.qpos[self.robot_qadr]

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._reset_state()
        obs = self._observation()
        self._last_obs = obs
        return obs, self._info(self._eval)

    def _reset_state(self) -> None:
        m, d = self.model, self.data
        rng = self.np_random
        mujoco.mj_resetData(m, d)
        self._dr_sample = {}
        if self._randomizer is not None:
            self._dr_sample = self._randomizer.apply(m, rng)
        d.qpos[self.robot_qadr] = self.robot_home
        d.ctrl[:] = self.ctrl_home
        self.task.reset(self, rng)
        mujoco.mj_forward(m, d)
        if self.task.settle_steps:
            mujoco.mj_step(m, d, nstep=self.task.settle_steps)
            d.time = 0.0
        self.task.after_settle(self)
        mujoco.mj_forward(m, d)
        if getattr(self, "executor", None) is not None:
            self.executor.reset()
        self._noise_rng = np.random.default_rng(rng.integers(2**63)) \
            if self.randomization is not None else None
        self._n_diverged = self._n_warnings()
        self._eval = self.task.evaluate(self)
        self._achieved = self.task.achieved_goal(self)
        self._desired = self.task.desired_goal(self)
        self._last_reward = self._reward(self._eval)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape} with values in "
                             f"[-1, 1]; got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, with values in [-1, 1]; got {a}")
        a = np.clip(a, -1.0, 1.0)
        m, d = self.model, self.data
        act = self.active_actuators
        exec_info = None
        if self.action_mode == "joint_pos":
            d.ctrl[act] = self._act_low + (a + 1.0) * 0.5 * self._act_span
        elif self.action_mode == "keypoints":
            d.ctrl[:], exec_info = self.executor.solve(self._keypoint_command(a))
        else:
            np.clip(d.ctrl[act] + a * self._delta_max, self.ctrl_low[act], self.ctrl_high[act],
                    out=a)
            d.ctrl[act] = a
        mujoco.mj_step(m, d, nstep=self.n_substeps)
        if self._n_warnings() > self._n_diverged or not np.isfinite(
                d.qpos.sum() + d.qvel.sum()):
            return self._unstable()
        self.task.after_step(self)
        ev = self.task.evaluate(self)
        self._eval = ev
        obs = self._observation()
        self._last_obs = obs
        reward = self._reward(ev)
        self._last_reward = reward
        info = self._info(ev)
        if exec_info is not None:
            info.update(exec_info)
        return obs, reward, False, False, info

    def _keypoint_command(self, a: np.ndarray):
        """Action in [-1, 1] -> keypoint targets within the documented box around the current
        keypoint positions (and palm orientation)."""
        from dexenvs.control.keypoints import KEYPOINT_BOX, PALM_TURN_BOX, KeypointCommand

        ex = self.executor
        k = len(ex.keypoints)
        targets = ex.current_keypoints() + KEYPOINT_BOX * a[:3 * k].reshape(k, 3)
        quat = None
        if ex.orientation:
            cur = np.zeros(4)
            mujoco.mju_mat2Quat(cur, self.data.site_xmat[self.palm_site])
            turn = np.zeros(4)
            mujoco.mju_axisAngle2Quat(turn, a[3 * k:] / max(np.linalg.norm(a[3 * k:]), 1e-12),
                                      PALM_TURN_BOX * float(np.linalg.norm(a[3 * k:])))
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, turn, cur)
        return KeypointCommand(targets, quat, horizon=self.control_dt)

    def _n_warnings(self) -> int:
        w = self.data.warning.number
        return int(w[_DIVERGENCE_WARNINGS].sum())

    def _unstable(self):
        """MuJoCo diverged: report the last finite observation and truncate."""
        self._n_diverged = self._n_warnings()
        info = self._info(self._eval)
        info["sim_unstable"] = True
        last = self._last_obs
        obs = {k: v.copy() for k, v in last.items()} if isinstance(last, dict) else last.copy()
        return obs, self._last_reward, False, True, info

    def _reward(self, ev: StepEval) -> float:
        if self.goal_env:
            # from the float32 goals the observation carries, so that compute_reward on stored
            # (or relabelled) observations reproduces it exactly
            return float(self._compute_goal_reward(self._achieved.astype(np.float32),
                                                   self._desired.astype(np.float32), None))
        if self.reward_type == "sparse":
            return 0.0 if ev.success else -1.0
        return float(sum(ev.reward_terms.values()))

    def _info(self, ev: StepEval) -> dict[str, Any]:
        if self.goal_env:
            terms = {"goal": self._last_reward}
        elif self.reward_type == "sparse":
            terms = {"sparse": 0.0 if ev.success else -1.0}
        else:
            terms = dict(ev.reward_terms)
        info = {"is_success": bool(ev.success), "failed": bool(ev.failed), "reward_terms": terms,
                "sim_unstable": False}
        info.update(ev.metrics)
        return info

    def _compute_goal_reward(self, achieved_goal, desired_goal, info):
        """Batched goal reward (GoalEnv API, ``compute_reward`` with ``goal_env=True``); equals
        the reward ``step`` returned."""
        r = self.task.goal_reward(np.asarray(achieved_goal, dtype=np.float64),
                                  np.asarray(desired_goal, dtype=np.float64),
                                  self.reward_type == "sparse")
        return r

    # ------------------------------------------------------------------ observation
    def _observation(self):
        d = self.data
        qpos = d.qpos[self.robot_qadr]
        qvel = d.qvel[self.robot_dofadr]
        if self._noise_rng_active():
            s = self.randomization.obs_noise
            qpos = qpos + self._noise_rng.normal(0.0, s, qpos.shape)
            qvel = qvel + self._noise_rng.normal(0.0, 10 * s, qvel.shape)
        ctrl = (d.ctrl - self._ctrl_mid) / self._ctrl_half
        parts = [qpos, qvel, ctrl, self.task.observation(self)]
        self._achieved = self.task.achieved_goal(self)
        self._desired = self.task.desired_goal(self)
        if not self.goal_env:
            parts.append(self._desired)
        if self.touch:
            parts.append(d.sensordata[self._touch_adr])
        flat = np.concatenate(parts).astype(np.float32)
        if not self.goal_env:
            return flat
        return {"observation": flat, "achieved_goal": self._achieved.astype(np.float32),
                "desired_goal": self._desired.astype(np.float32)}

    def _noise_rng_active(self) -> bool:
        return getattr(self, "_noise_rng", None) is not None and self.randomization.obs_noise > 0

    @property
    def obs_layout(self) -> dict[str, slice]:
        """Slices of the flat observation (``observation`` key with ``goal_env``)."""
        n_r, n_u = len(self.robot_joints), self.model.nu
        n_t = len(self.task.observation(self))
        sizes = [("robot_qpos", n_r), ("robot_qvel", n_r), ("ctrl", n_u), ("task", n_t)]
        if not self.goal_env:
            sizes.append(("desired_goal", len(self.task.desired_goal(self))))
        if self.touch:
            sizes.append(("touch", len(TOUCH_SENSORS)))
        out, start = {}, 0
        for name, n in sizes:
            out[name] = slice(start, start + n)
            start += n
        return out

    @staticmethod
    def _space_like(obs) -> spaces.Space:
        if isinstance(obs, dict):
            return spaces.Dict({k: spaces.Box(-np.inf, np.inf, v.shape, np.float32)
                                for k, v in obs.items()})
        return spaces.Box(-np.inf, np.inf, obs.shape, np.float32)

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'"
                            " to gym.make")
            return None
        if self.render_mode == "human":
            if self._viewer is None:
                from mujoco import viewer

                self._viewer = viewer.launch_passive(self.model, self.data)
            self._viewer.sync()
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
        self._renderer.update_scene(self.data, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    # ------------------------------------------------------------------ pickling
    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None
        state["_viewer"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
