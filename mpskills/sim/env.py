"""A batch of MuJoCo simulations of one robot scene as one TorchRL environment."""

from __future__ import annotations

import copy
import math
import numbers
import warnings

import mujoco
import numpy as np
import torch
from mujoco.batch import Batch, SimulationError
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data import Binary, Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase

from mpskills.random import STREAM_SCENE, STREAM_START, episode_keys, keyed_normal, keyed_uniform

_VEL = mujoco.mjtStage.mjSTAGE_VEL
# the warnings that signal a diverging simulation (MuJoCo then auto-resets that MjData)
_DIVERGENCE_WARNINGS = [
    int(w)
    for w in (
        mujoco.mjtWarning.mjWARN_BADQPOS,
        mujoco.mjtWarning.mjWARN_BADQVEL,
        mujoco.mjtWarning.mjWARN_BADQACC,
        mujoco.mjtWarning.mjWARN_BADCTRL,
    )
]


def _check_number(name: str, value, *, low: float = -math.inf, strict: bool = False, finite: bool = True) -> float:
    """`value` as a float, else ValueError naming `name`: not NaN, finite if `finite`, `> low` if `strict` else `>= low`."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if math.isnan(number) or (finite and math.isinf(number)) or number < low or (strict and number == low):
        bound = [] if low == -math.inf else [f"{'>' if strict else '>='} {low:g}"]
        raise ValueError(f"{name} must be {' and '.join(bound + ['finite' if finite else 'not NaN'])}, got {value!r}")
    return number


def _check_count(name: str, value) -> int:
    """`value` as an int if it is a positive integer (a NumPy one too), else ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


# the components of a x b: (a_y b_z, a_z b_x, a_x b_y) less (a_z b_y, a_x b_z, a_y b_x)
_CROSS_A, _CROSS_B = np.array([1, 2, 0, 2, 0, 1]), np.array([2, 0, 1, 1, 2, 0])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product ``a x b`` of ``[N, 3]`` arrays, ``(a_y b_z - a_z b_y, ...)``, its six products in one
    multiplication: ``np.cross``'s arithmetic without its per-call overhead."""
    products = a[:, _CROSS_A] * b[:, _CROSS_B]
    return products[:, :3] - products[:, 3:]


class _FlatStepMDP:
    """``step_mdp`` of an env whose observation and done keys are flat (see ``BatchedMujocoEnv._step_mdp``): the root's
    entries less ``dropped`` (nested ones shallow-copied), then ``"next"``'s ``carried`` ones (one pass over its
    entries), in one TensorDict; TorchRL's ``fallback`` for a tensordict of another type, with named dimensions or
    whose ``"next"`` lacks a carried key."""

    def __init__(self, carried: frozenset, dropped: frozenset, fallback):
        self.carried, self.dropped, self.fallback = carried, dropped, fallback

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if type(tensordict) is not TensorDict or tensordict._has_names():
            return self.fallback(tensordict)
        carried = {key: value for key, value in tensordict.get("next").items() if key in self.carried}
        if len(carried) != len(self.carried):
            return self.fallback(tensordict)
        values = {key: value if isinstance(value, torch.Tensor) or not is_tensor_collection(value) else value.copy()
                  for key, value in tensordict.items() if key not in self.dropped}
        values.update(carried)
        return TensorDict._new_unsafe(values, batch_size=tensordict.batch_size, device=tensordict.device)


def _robot_name(robot) -> str:
    """The robot's name: its ``name`` attribute, else the model name MuJoCo took from the URDF's ``<robot name>``."""
    return getattr(robot, "name", None) or robot.mj_model.names[: robot.mj_model.names.index(b"\0")].decode()


def _numpy_global_state() -> tuple:
    """NumPy's global (legacy ``np.random``) generator's state as a comparable tuple: its MT19937 key's bytes, its
    position in the key (a draw that does not exhaust the key moves only that) and the cached Gaussian."""
    _, key, position, has_gauss, gauss = np.random.get_state(legacy=True)
    return key.tobytes(), position, has_gauss, gauss


def _excluded_pairs(model: mujoco.MjModel) -> list[tuple[str, str]]:
    """The body-name pairs of ``model``'s contact exclusions (``<exclude>``; signature ``(b1 << 16) + b2``)."""
    return [(model.body(int(sig) >> 16).name, model.body(int(sig) & 0xFFFF).name) for sig in model.exclude_signature]


def _missing_exclusions(robot_model: mujoco.MjModel, scene: mujoco.MjModel) -> list[tuple[str, str]]:
    """The robot's excluded body pairs that ``scene`` neither excludes nor filters as parent and child (MuJoCo's rule on
    the bodies' weld ids), and whose geoms can collide there (contype/conaffinity)."""
    excluded = set(_excluded_pairs(scene))
    missing = []
    for pair in _excluded_pairs(robot_model):
        if pair in excluded or pair[::-1] in excluded:
            continue
        try:
            ids = [scene.body(name).id for name in pair]
        except KeyError:
            continue
        weld = [int(scene.body_weldid[i]) for i in ids]
        parent = [int(scene.body_weldid[scene.body_parentid[w]]) for w in weld]
        if weld[0] == weld[1] or weld[0] == parent[1] != 0 or weld[1] == parent[0] != 0:
            continue  # MuJoCo's own parent-child filter drops them (a parent welded to the world is not filtered)
        geoms = [np.flatnonzero(scene.geom_bodyid == i) for i in ids]
        if any(scene.geom_contype[a] & scene.geom_conaffinity[b] or scene.geom_contype[b] & scene.geom_conaffinity[a]
               for a in geoms[0] for b in geoms[1]):
            missing.append(pair)
    return missing


class BatchedMujocoEnv(EnvBase):
    """``num_envs`` MuJoCo simulations of one robot scene, stepped closed loop as one TorchRL env.

    Dynamics: ``M(q) q'' + h(q, q') = u`` integrated by MuJoCo (``M qacc = qfrc_applied + qfrc_passive
    - qfrc_bias + qfrc_constraint``). The action ``u`` (``"action"``, joint torques ``[N, n_dofs]``) is
    clipped to the robot's effort limits and applied through ``qfrc_applied`` on the robot's DoFs, so a
    scene needs no actuators and a URDF-derived model works as is. Each control step holds ``u`` for
    ``frame_skip`` MuJoCo substeps (zero-order hold), all ``N`` simulations in one
    ``mujoco.batch.Batch.step`` call; the control period is ``dt = frame_skip * model.opt.timestep``.

    Observations (``dtype``, default float64, on ``device``): ``"q"``, ``"qd"`` ``[N, n_dofs]``,
    ``"ee_pos"``, ``"ee_vel"`` ``[N, 3]`` (world frame origin of the body ``robot.ee_link`` and its linear
    velocity ``v = v_c + w x (p - c)`` from MuJoCo's com-based ``cvel``), ``"time"`` ``[N, 1]``,
    ``"unstable"`` ``[N, 1]`` (bool), plus the task's own. With ``dynamics_observations`` also MuJoCo's
    own rigid-body model at the observed state, for controllers that use the simulator's model:
    ``"mass_matrix"`` ``M(q)`` ``[N, n_dofs, n_dofs]`` and ``"bias_forces"`` ``h(q, q') = qfrc_bias``
    ``[N, n_dofs]`` (the robot's block; current because every call ends at ``mjSTAGE_VEL``). Episodes have a fixed horizon of ``horizon``
    control steps, after which ``"truncated"`` (and ``"done"``) is set; ``"terminated"`` is the task's
    terminal condition (none by default).

    Episode numbering and randomness: row ``i`` of this env is the global slot ``s = slot_offset + i`` of
    ``total_slots`` (default ``0`` and ``N``; a collector places each worker's env with ``assign_slots``),
    and the ``r``-th episode the row starts since seeding is the global episode ``e = r * total_slots + s``.
    A batch of ``k * total_slots`` episodes that starts with a reset of every row therefore holds the
    episodes ``t B .. t B + B - 1`` at its ``t``-th repetition, however the slots are split over envs and
    workers. A reset of a row that has not stepped since its last reset keeps the row's episode number
    (the episode never ran). The observations ``"episode"`` (``e``) and ``"episode_key"``
    (``mpskills.random.episode_keys(seed, e)``), ``[N, 1]`` int64, fixed at the row's reset (a renumbering
    shows at the next one), carry them to the policy, which draws
    the episode's exploration from the key; the start perturbation is drawn from it too
    (``_start_normal``/``_start_uniform``), so an episode is the same wherever it runs. ``set_seed(seed)``
    sets the key seed and restarts the numbering (an unseeded env draws a non-deterministic seed); the
    numbering is the module's extra state, so ``state_dict()``/``load_state_dict()`` checkpoint and resume it.

    A start state that is not finite (``_initial_state`` or ``_reset_scene`` made a NaN) raises a ``ValueError`` at
    the reset: MuJoCo would replace it by the model's defaults, and the episode would run from there unflagged.

    Instability: a simulation whose state becomes non-finite, that raises a MuJoCo divergence warning
    (bad qpos/qvel/qacc/ctrl) or a ``SimulationError`` gets ``"unstable"`` set and reward
    ``unstable_reward`` at that step; it is then reset to the model's defaults and frozen there (not
    stepped, zero reward, its clock still advancing) until the horizon, so the batch stays a
    ``[N, horizon]`` block of fixed-horizon episodes and the other simulations go on.

    Writing a task (subclass this class; ``mpskills.sim.register_task`` makes it available to
    ``make_env``; register it at the import of the module that defines it, so that a collector's worker
    processes, which import that module, and ``load_skill``'s ``Skill.make_env`` find it):

    - scene: override ``_build_model(self) -> mujoco.MjModel`` (default: ``robot.mj_model``). The
      scene must contain the robot's joints under their names (extra bodies/joints are fine). Start it from
      ``self._robot_spec()`` (``robot.mj_spec()``: the robot's ``mujoco.MjSpec`` with its meshes found and
      ``robot.mj_model``'s contact exclusions), add bodies, geoms, joints and sites to its ``worldbody`` and return
      ``spec.compile()``; a scene that lacks the exclusions where the links can collide warns
      (``MjSpec.from_file(robot.urdf_path)`` alone: planar3's base and first link touch at every configuration,
      and a ``package://`` mesh does not open). The URDF's ``<mujoco>`` compiler options apply to added
      bodies too (e.g. give a free body its ``mass`` and ``inertia`` where inertia is not inferred from geoms);
    - set-up: override ``_setup_task(self)`` to compute what needs the compiled scene (targets from
      ``_ee_position_at(q)``, bound ``batch`` fields, qpos/dof addresses ``self.model.joint(name).qposadr``);
      it runs before the specs are made;
    - reset distribution: override ``_initial_state(self, ids) -> (q0, qd0)`` ``[n, n_dofs]`` (tensors or
      arrays, broadcast to that shape) for the resetting rows ``ids`` (default: ``self.q0`` plus
      ``init_noise`` times ``self._start_normal(ids, n_dofs)``, zero velocity) and, for state outside the
      robot, ``_reset_scene(self, ids)`` (after ``Batch.reset`` to the model's defaults, before the forward
      pass), writing rows ``ids`` of the bound arrays ``self._qpos`` / ``self._qvel`` (``[N, nq]``, ``[N, nv]``)
      or of other ``self.batch.bind(field)`` arrays (``mocap_pos``) and keeping per-episode task values (a target)
      in attributes of its own. Draw the episode's randomness from ``self._start_uniform(ids, width)`` (stream
      ``STREAM_SCENE``) or ``self._start_normal(ids, width, stream)``: element ``j`` of a stream is one number of
      the episode, so two calls with the same stream return the same numbers (draw all of a reset's scene
      randomness in one call of the total width and split its columns, or give each quantity a stream of its
      own, ``mpskills.random.STREAM_USER + i``, above the library's streams), and a normal draw of a stream is
      ``Phi^-1`` of its uniform one. A reset hook that draws from torch's or NumPy's global generator warns (once per env): those
      draws are not the episode's, so episodes would differ between backends, workers and runs;
    - reward: implement ``_reward(self, obs, action) -> [N]`` (or ``[N, 1]``; another floating dtype or device,
      or a NumPy array, is converted to the env's; another shape is a ``ValueError``) from the observation
      TensorDict after the step and the applied (clipped) torques; ``self.step_count`` ``[N]`` is the index of the
      step just taken (1 .. horizon) and ``self.dt`` the control period;
    - termination: override ``_terminated(self, obs) -> [N]`` bool (default: never; anything else is a
      ``ValueError``). ``make_collector``'s batches are fixed-horizon episodes and refuse an episode that ended
      early, so a terminal condition serves ``env.rollout`` only;
    - extra observations: override ``_task_observation_spec(self) -> dict[str, TensorSpec]`` (shapes
      with the leading ``N``, else a ``ValueError`` naming the key) and ``_task_observations(self) ->
      dict[str, Tensor]`` in the env's ``dtype`` on its ``device`` (``self._tensor(array)`` makes them; one on
      another device is moved). Their shape and dtype are checked against the spec at the first observation (a
      specified key that is missing, or one of another shape or dtype, is a ``ValueError`` naming it). A returned tensor may
      be a task attribute changed in place at the next reset, or a view of MuJoCo's arrays (basic slicing of
      ``self._qpos``): every step's observation is a snapshot (the first observation's tensors are cloned, and
      after that those that share their memory with the previous observation's same key), so a recorded episode
      never changes afterwards; a hook that returns new tensors is not copied;
    - horizon and control period: the ``horizon`` and ``frame_skip`` constructor arguments (a subclass
      passes its defaults to ``super().__init__``); ``timestep`` overrides the scene's.

    Args:
        robot: a ``mpskills.robots.Robot`` (or anything with its ``mj_model``, ``joint_names``,
            ``ee_link``, ``effort_limits``).
        num_envs: number of parallel simulations ``N``.
        horizon: control steps per episode.
        frame_skip: MuJoCo substeps per control step.
        timestep: MuJoCo integration step in seconds; ``None`` keeps the scene's.
        q0: initial joint configuration ``[n_dofs]``; ``None`` gives zeros clamped into the joint limits.
        init_noise: standard deviation of the Gaussian noise added to ``q0`` at every reset.
        dynamics_observations: add ``"mass_matrix"`` and ``"bias_forces"`` to the observations.
        unstable_reward: the reward of the step at which a simulation goes unstable.
        device: where the TensorDicts live (physics always runs on CPU).
        dtype: floating dtype of observations and actions.
        nthread: threads of ``mujoco.batch`` (0: all CPUs).
        seed: the episode keys' seed (``None``: a non-deterministic one).
    """

    batch_locked = True
    _has_frame_skip = True  # substeps run inside mujoco.batch: keep TorchRL from adding a FrameSkipTransform

    def __init__(
        self,
        robot,
        num_envs: int = 1,
        *,
        horizon: int = 100,
        frame_skip: int = 5,
        timestep: float | None = None,
        q0=None,
        init_noise: float = 0.0,
        dynamics_observations: bool = False,
        unstable_reward: float = -1e4,
        device=None,
        dtype: torch.dtype = torch.float64,
        nthread: int = 0,
        seed: int | None = None,
    ):
        num_envs, horizon, frame_skip = (_check_count(name, value) for name, value in
                                         (("num_envs", num_envs), ("horizon", horizon), ("frame_skip", frame_skip)))
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise ValueError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        init_noise = _check_number("init_noise", init_noise, low=0.0)
        unstable_reward = _check_number("unstable_reward", unstable_reward, finite=False)
        super().__init__(device=torch.device("cpu") if device is None else device, batch_size=[num_envs])
        # whether NumPy's float64 arrays already are observations (then _tensor and _as_mask convert none)
        self._numpy_native = self.device.type == "cpu" and dtype == torch.float64
        self.robot = robot
        self.num_envs, self.horizon, self.frame_skip = num_envs, horizon, frame_skip
        self.init_noise, self.unstable_reward, self.dtype = init_noise, unstable_reward, dtype
        self.dynamics_observations = dynamics_observations
        self.model = self._build_model()
        missing = _missing_exclusions(robot.mj_model, self.model)
        if missing:
            warnings.warn(f"{type(self).__name__}._build_model: the scene lacks the robot model's contact exclusions "
                          f"{missing} (links joined by a joint, which can then touch, as planar3's base and first link "
                          f"do at every configuration); build the scene from self._robot_spec(), which has them",
                          RuntimeWarning, stacklevel=3)
        if timestep is not None:
            self.model.opt.timestep = _check_number("timestep", timestep, low=0.0, strict=True)
        self.dt = frame_skip * self.model.opt.timestep
        self._index_robot()
        self.q0 = self._default_q0(q0)
        self.batch = Batch(self.model, num_envs, nthread=nthread, persistent=True)
        self._bind()
        self.slot_offset, self.total_slots, self._first_round = 0, num_envs, 0
        self._rows = np.arange(num_envs)
        self._round = np.zeros(num_envs, dtype=np.int64)  # each row's episode count r since seeding
        self._used = np.zeros(num_envs, dtype=bool)  # whether the row's current episode has stepped
        self._keys = torch.zeros(num_envs, dtype=torch.int64)  # of the rows' current episodes (CPU)
        self._set_seed(seed)
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._unstable = np.zeros(num_envs, dtype=bool)
        self._warned_unkeyed = False
        self._constant_observations()
        self._setup_task()
        self._make_specs()

    # ---------------------------------------------------------------- task extension points
    def _build_model(self) -> mujoco.MjModel:
        """The MuJoCo scene; default a copy of the robot alone (so ``timestep`` leaves the robot's model as is)."""
        return copy.copy(self.robot.mj_model)

    def _robot_spec(self) -> mujoco.MjSpec:
        """A ``mujoco.MjSpec`` of the robot's URDF to add a task's scene elements to (``spec.worldbody.add_body(...)``,
        then ``spec.compile()`` in ``_build_model``): ``robot.mj_spec()``, with its meshes found (``package://``) and
        the contact exclusions between the two links of every joint. ``MjSpec.from_file(robot.urdf_path)`` alone has
        neither: it cannot open a ``package://`` mesh, and planar3's base and first link touch at every
        configuration."""
        return self.robot.mj_spec()

    def _setup_task(self) -> None:
        """Task set-up once the scene, ``q0``, ``dt`` and ``batch`` exist, before the specs; default none."""

    def _initial_state(self, ids: np.ndarray):
        """Initial ``(q, qd)`` ``[n, n_dofs]`` (float64, CPU) of the resetting simulations ``ids`` ``[n]``."""
        noise = self._start_normal(ids, self.n_dofs)
        return self.q0 + self.init_noise * noise, torch.zeros(len(ids), self.n_dofs, dtype=torch.float64)

    def _reset_scene(self, ids: np.ndarray) -> None:
        """Set the state of the scene outside the robot for simulations ``ids``; default none."""

    def _reward(self, obs: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        """Reward ``[N]`` of the step just taken."""
        raise NotImplementedError(f"{type(self).__name__} must implement _reward(obs, action)")

    def _terminated(self, obs: TensorDictBase) -> torch.Tensor:
        """Task terminal condition ``[N]`` (bool); default never."""
        return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def _task_observation_spec(self) -> dict:
        """Specs of the task's extra observations (shapes lead with ``N``); default none."""
        return {}

    def _task_observations(self) -> dict:
        """The task's extra observations, matching ``_task_observation_spec``; default none."""
        return {}

    # ---------------------------------------------------------------- episodes and their randomness
    @property
    def episode(self) -> torch.Tensor:
        """Global number ``e = r * total_slots + slot_offset + row`` of each row's current episode ``[N]`` (int64)."""
        return torch.from_numpy(self._round * self.total_slots + (self.slot_offset + self._rows))

    def assign_slots(self, offset: int, total: int, first_round: int = 0) -> None:
        """Make rows ``0 .. N-1`` the global slots ``offset .. offset + N - 1`` of ``total``, numbering from round
        ``first_round`` (the episode ``first_round * total + s`` is the next one slot ``s`` starts; e.g. the
        first batch still to do when resuming). Takes effect at the next reset; ``set_seed`` keeps it."""
        for name, value in (("offset", offset), ("total", total), ("first_round", first_round)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        if offset + self.num_envs > total:
            raise ValueError(f"slots: offset + num_envs = {offset} + {self.num_envs} must be <= total = {total}")
        self.slot_offset, self.total_slots, self._first_round = offset, total, first_round
        self._restart_numbering()

    def _restart_numbering(self) -> None:
        self._round[:] = self._first_round
        self._used[:] = False

    def _start_normal(self, ids: np.ndarray, width: int, stream: int = STREAM_START) -> torch.Tensor:
        """Standard normal draws ``[n, width]`` (float64, CPU) of the episodes starting in rows ``ids``."""
        return keyed_normal(self._keys[ids], (width,), stream)

    def _start_uniform(self, ids: np.ndarray, width: int, stream: int = STREAM_SCENE) -> torch.Tensor:
        """Uniform draws in ``(0, 1)`` ``[n, width]`` (float64, CPU) of the episodes starting in rows ``ids``."""
        return keyed_uniform(self._keys[ids], (width,), stream)

    def get_extra_state(self) -> dict:
        """The episode numbering (key seed, slots, each row's round), so that a checkpoint resumes it."""
        return {"seed": self.episode_seed, "slot_offset": self.slot_offset, "total_slots": self.total_slots,
                "first_round": self._first_round, "round": torch.from_numpy(self._round.copy()),
                "used": torch.from_numpy(self._used.copy())}

    def set_extra_state(self, state: dict) -> None:
        if state["round"].shape != (self.num_envs,):
            raise ValueError(f"state: the numbering of {state['round'].shape[0]} rows, this env has {self.num_envs}")
        self.episode_seed = state["seed"]
        self.slot_offset, self.total_slots, self._first_round = state["slot_offset"], state["total_slots"], state["first_round"]
        self._round[:], self._used[:] = state["round"].numpy(), state["used"].numpy()

    # ---------------------------------------------------------------- construction helpers
    @property
    def n_dofs(self) -> int:
        return len(self._dof)

    @property
    def step_count(self) -> torch.Tensor:
        """Control steps taken in each simulation's episode ``[N]`` (long)."""
        return torch.from_numpy(self._steps.copy()).to(self.device)

    def _index_robot(self) -> None:
        model = self.model
        qadr, dadr = [], []
        for name in self.robot.joint_names:
            try:
                joint = model.joint(name)
            except KeyError:
                raise ValueError(f"robot joint {name!r} is not in the scene model") from None
            if int(joint.type[0]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise ValueError(f"robot joint {name!r} must be a hinge or slide joint")
            qadr.append(int(joint.qposadr[0]))
            dadr.append(int(joint.dofadr[0]))
        self._qadr, self._dof = np.array(qadr), np.array(dadr)
        try:
            self._ee_body = model.body(self.robot.ee_link).id
        except KeyError:
            raise ValueError(f"ee_link {self.robot.ee_link!r} is not a body of the scene model") from None
        self._ee_root = int(model.body_rootid[self._ee_body])
        effort = torch.as_tensor(self.robot.effort_limits, dtype=torch.float64).cpu().numpy()
        if effort.shape != (len(qadr),) or not (effort > 0).all():
            raise ValueError(f"robot.effort_limits must be positive with shape [{len(qadr)}], got {effort}")
        self._effort, self._effort_low = effort, -effort

    def _default_q0(self, q0) -> torch.Tensor:
        limits = torch.as_tensor(self.robot.joint_limits, dtype=torch.float64).cpu()
        if q0 is None:
            return torch.zeros(self.n_dofs, dtype=torch.float64).clamp(limits[:, 0], limits[:, 1])
        q0 = torch.as_tensor(q0, dtype=torch.float64).cpu()
        if q0.shape != (self.n_dofs,) or not torch.isfinite(q0).all():
            raise ValueError(f"q0 must be a finite [{self.n_dofs}] joint configuration, got shape {tuple(q0.shape)}")
        return q0

    def _bind(self) -> None:
        b = self.batch
        self._qpos, self._qvel, self._time = b.bind("qpos"), b.bind("qvel"), b.bind("time")
        self._qfrc = b.bind("qfrc_applied")
        self._xpos, self._cvel, self._subtree_com = b.bind("xpos"), b.bind("cvel"), b.bind("subtree_com")
        self._warnings_seen = self._divergence_warnings()
        if self.dynamics_observations:
            self._mass, self._bias = b.bind("M"), b.bind("qfrc_bias")
            # M is stored as the lower triangle in CSR order: entry k is (row i, column M_colind[k]); the robot's
            # block [n_dofs, n_dofs] gathers entry (max(a, b), min(a, b)) for its DoFs a, b (0 where M has none)
            rows = np.repeat(np.arange(self.model.nv), self.model.M_rownnz)
            entry = {(i, j): k for k, (i, j) in enumerate(zip(rows.tolist(), self.model.M_colind.tolist()))}
            pairs = np.array([[entry.get((max(a, b), min(a, b)), -1) for b in self._dof] for a in self._dof])
            self._mass_entry, self._mass_present = pairs.clip(min=0), pairs >= 0
            self._mass_sparse = not self._mass_present.all()

    def _make_specs(self) -> None:
        n, d, shape = self.num_envs, self.n_dofs, self.batch_size
        f = dict(dtype=self.dtype, device=self.device)
        self._task_specs = dict(self._task_observation_spec())
        for key, spec in self._task_specs.items():
            if isinstance(spec, TensorSpec) and spec.shape[:1] != shape:
                raise ValueError(f"{type(self).__name__}._task_observation_spec()[{key!r}]: the shape must lead with "
                                 f"num_envs = {n}, got {list(spec.shape)}")
        self._task_held = None  # the previous _task_observations() output (None: none yet), see _task_values
        self.observation_spec = Composite(
            q=Unbounded((n, d), **f),
            qd=Unbounded((n, d), **f),
            ee_pos=Unbounded((n, 3), **f),
            ee_vel=Unbounded((n, 3), **f),
            time=Unbounded((n, 1), **f),
            unstable=Binary(n=1, shape=(n, 1), dtype=torch.bool, device=self.device),
            episode=Unbounded((n, 1), dtype=torch.int64, device=self.device),
            episode_key=Unbounded((n, 1), dtype=torch.int64, device=self.device),
            **self._dynamics_spec(),
            **self._task_specs,
            shape=shape,
        )
        effort = torch.as_tensor(self._effort, **f)
        self.action_spec = Bounded(low=-effort.expand(n, d), high=effort.expand(n, d), shape=(n, d), **f)
        self.reward_spec = Unbounded((n, 1), **f)
        flag = dict(n=1, shape=(n, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=Binary(**flag), terminated=Binary(**flag), truncated=Binary(**flag), shape=shape)

    def _ee_position_at(self, q) -> torch.Tensor:
        """End-effector position ``[3]`` (float64) of the scene at one configuration ``q`` ``[n_dofs]``, by MuJoCo."""
        data = mujoco.MjData(self.model)
        data.qpos[self._qadr] = torch.as_tensor(q, dtype=torch.float64).cpu().numpy()
        mujoco.mj_kinematics(self.model, data)
        return torch.from_numpy(data.xpos[self._ee_body].copy())

    def _dynamics_spec(self) -> dict:
        if not self.dynamics_observations:
            return {}
        n, d = self.num_envs, self.n_dofs
        f = dict(dtype=self.dtype, device=self.device)
        return {"mass_matrix": Unbounded((n, d, d), **f), "bias_forces": Unbounded((n, d), **f)}

    # ---------------------------------------------------------------- observation
    def _dynamics(self) -> dict:
        """The robot's block of MuJoCo's ``M`` (gathered from its sparse lower triangle) and ``qfrc_bias``."""
        block = self._mass[:, self._mass_entry]
        if self._mass_sparse:
            block = np.where(self._mass_present, block, 0.0)
        return {"mass_matrix": self._tensor(block), "bias_forces": self._tensor(self._bias[:, self._dof])}

    def _divergence_warnings(self) -> np.ndarray:
        return self.batch.warning[:, _DIVERGENCE_WARNINGS, 1].sum(axis=1)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """``array`` as a tensor of the env's dtype on its device (sharing ``array``'s memory where it already is one)."""
        tensor = torch.from_numpy(array)
        if self._numpy_native and array.dtype == np.float64:
            return tensor
        return tensor.to(device=self.device, dtype=self.dtype)

    def _tensordict(self, values: dict, checked: dict) -> TensorDict:
        """``values`` (the env's own, made right) and ``checked`` (what a task's hook returned) as one TensorDict of batch
        size ``[N]`` on the env's device. Where every ``checked`` value already is a tensor there with leading dimension
        ``N`` it is built as is, without TensorDict's per-entry validation (``TensorDict._new_unsafe``, as TorchRL's own
        ``GymLikeEnv`` builds its steps); anything else (a value on another device, a nested dict) goes through the
        validating constructor, which moves and checks it."""
        n, device = self.num_envs, self.device
        values.update(checked)
        for value in checked.values():
            if not (isinstance(value, torch.Tensor) and value.ndim and value.shape[0] == n and value.device == device):
                return TensorDict(values, batch_size=self.batch_size, device=device)
        return TensorDict._new_unsafe(values, batch_size=self.batch_size, device=device)

    def _observe(self) -> TensorDict:
        p = self._xpos[:, self._ee_body]
        cvel = self._cvel[:, self._ee_body]  # [rot; lin] about the subtree com of the root body
        ee_vel = cvel[:, 3:] + _cross(cvel[:, :3], p - self._subtree_com[:, self._ee_root])
        obs = {
            "q": self._tensor(self._qpos[:, self._qadr]),
            "qd": self._tensor(self._qvel[:, self._dof]),
            "ee_pos": self._tensor(p.copy()),
            "ee_vel": self._tensor(ee_vel),
            "time": self._tensor(self._time[:, None].copy()),
            **self._constant,
        }
        if self.dynamics_observations:
            obs.update(self._dynamics())
        return self._tensordict(obs, self._task_values())

    def _task_values(self) -> dict:
        """``_task_observations()`` made safe to record: a NumPy array becomes a tensor; a value with a spec must match
        its shape and dtype (checked at the first observation, where a spec key the hook did not return is refused
        too; one on another device is moved by ``_tensordict``); and a tensor whose memory the previous observation's
        same key also used (the task's own attribute, a view of MuJoCo's arrays) is cloned, so that a later in-place
        change -- the next reset's targets, the next step's state -- cannot rewrite the episodes already recorded.
        The first observation's tensors are all cloned (nothing to compare them with yet); a hook returning fresh
        tensors is never copied after that."""
        values = self._task_observations()
        if not isinstance(values, dict):
            raise ValueError(f"{type(self).__name__}._task_observations must return a dict of tensors, got "
                             f"{type(values).__name__}")
        held = self._task_held
        if held is None:  # the first observation: checked against the specs, every tensor cloned
            values = self._check_task_values(values)
            out = {key: value.clone() if isinstance(value, torch.Tensor) else value for key, value in values.items()}
        else:
            out = values
            for key, value in values.items():
                if isinstance(value, torch.Tensor):
                    previous = held.get(key)
                    if previous is not None and previous.data_ptr() == value.data_ptr():
                        out = dict(out) if out is values else out
                        out[key] = value.clone()
                elif isinstance(value, np.ndarray):  # a copy, so never the memory of the next step's array
                    out = dict(out) if out is values else out
                    out[key] = torch.from_numpy(value.copy())
        self._task_held = {key: value for key, value in values.items() if isinstance(value, torch.Tensor)}
        return out

    def _check_task_values(self, values: dict) -> dict:
        """``values`` checked against ``_task_observation_spec`` (NumPy arrays taken as tensors); ValueError naming
        the key where one differs in shape or dtype, or a specified key is missing."""
        name, specs = type(self).__name__, self._task_specs
        missing = sorted(set(specs) - set(values))
        if missing:
            raise ValueError(f"{name}._task_observations: the keys {missing} of _task_observation_spec are missing "
                             f"(returned {sorted(values)})")
        values = {key: torch.from_numpy(value.copy()) if isinstance(value, np.ndarray) else value
                  for key, value in values.items()}
        for key, spec in specs.items():
            value = values[key]
            if not isinstance(value, torch.Tensor) or not isinstance(spec, TensorSpec):
                continue
            if (value.shape, value.dtype) != (spec.shape, spec.dtype):  # another device is moved (_tensordict)
                raise ValueError(f"{name}._task_observations()[{key!r}]: expected shape {list(spec.shape)} and "
                                 f"{spec.dtype} as _task_observation_spec says, got shape {list(value.shape)} and "
                                 f"{value.dtype}")
        return values

    def _constant_observations(self) -> None:
        """``"unstable"``, ``"episode"`` and ``"episode_key"``, which change only at a reset or a divergence: made anew
        then (a step returns the same tensors until the next change, which nothing writes to)."""
        self._constant = {"unstable": self._as_mask(self._unstable[:, None].copy()),
                          "episode": self.episode[:, None].to(self.device),
                          "episode_key": self._keys[:, None].to(self.device, copy=True)}

    def _done_flags(self, obs: TensorDictBase) -> dict:
        truncated = self._as_mask((self._steps >= self.horizon)[:, None])
        terminated = self._terminated(obs)
        if not (isinstance(terminated, torch.Tensor) and terminated.dtype == torch.bool
                and terminated.numel() == self.num_envs):
            raise ValueError(f"{type(self).__name__}._terminated must return a bool tensor of shape [num_envs] = "
                             f"[{self.num_envs}], got {type(terminated).__name__}"
                             + (f" of {terminated.dtype}, shape {list(terminated.shape)}"
                                if isinstance(terminated, torch.Tensor) else ""))
        terminated = terminated.reshape(self.num_envs, 1).to(self.device)
        return {"done": terminated | truncated, "terminated": terminated, "truncated": truncated}

    # ---------------------------------------------------------------- EnvBase API
    def _set_seed(self, seed: int | None) -> None:
        """The episode keys' seed (``None``: a non-deterministic one, leaving torch's global generator alone);
        restarts the episode numbering."""
        self.episode_seed = torch.Generator().seed() if seed is None else int(seed)
        self._restart_numbering()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            ids = np.arange(self.num_envs)
        else:
            ids = np.flatnonzero(mask.reshape(self.num_envs).cpu().numpy())
        if len(ids):
            self._reset_sims(ids)
        obs = self._observe()
        return self._tensordict(dict(obs.items()), self._done_flags(obs))

    def _reset_sims(self, ids: np.ndarray) -> None:
        self._round[ids] += self._used[ids]  # a new episode number only where the last one ran
        self._used[ids] = False
        self._keys[ids] = episode_keys(self.episode_seed, self.episode[ids])
        sims = None if len(ids) == self.num_envs else ids  # all of them: MuJoCo's batch need not check the ids
        self.batch.reset(sims, stage=mujoco.mjtStage.mjSTAGE_NONE)
        generators = None if self._warned_unkeyed else (torch.random.get_rng_state(), _numpy_global_state())
        q, qd = self._start_state(ids)
        self._qpos[np.ix_(ids, self._qadr)] = q
        self._qvel[np.ix_(ids, self._dof)] = qd
        self._reset_scene(ids)
        self._check_unkeyed(generators)
        finite = np.isfinite(self._qpos[ids]).all(1) & np.isfinite(self._qvel[ids]).all(1)
        if not finite.all():  # MuJoCo would silently replace such a start by the model's defaults
            raise ValueError(f"reset: the start state of rows {ids[~finite].tolist()} is not finite; "
                             f"{type(self).__name__}'s _initial_state/_reset_scene or its start noise made it")
        self.batch.forward(sims, stage=_VEL)
        self._warnings_seen[ids] = self._divergence_warnings()[ids]
        self._steps[ids] = 0
        self._unstable[ids] = False
        self._constant_observations()

    def _start_state(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``_initial_state(ids)`` as float64 arrays ``[n, n_dofs]`` (tensors or arrays, broadcast); ValueError naming
        the hook where it returns no pair or a shape that does not broadcast."""
        name, shape = type(self).__name__, (len(ids), self.n_dofs)
        state = self._initial_state(ids)
        if not (isinstance(state, (tuple, list)) and len(state) == 2):
            raise ValueError(f"{name}._initial_state must return a pair (q, qd) of [n, n_dofs] = {list(shape)} "
                             f"tensors, got {type(state).__name__}")
        out = []
        for label, value in zip(("q", "qd"), state):
            if isinstance(value, torch.Tensor):
                value = value.detach()
                value = (value if value.dtype == torch.float64 and value.device.type == "cpu"
                         else value.to("cpu", torch.float64)).numpy()
            value = np.asarray(value, dtype=np.float64)
            try:
                np.broadcast_shapes(value.shape, shape)
            except ValueError:
                raise ValueError(f"{name}._initial_state: {label} must be [n, n_dofs] = {list(shape)} for the "
                                 f"{len(ids)} resetting rows, got shape {list(value.shape)}") from None
            out.append(value)
        return out[0], out[1]

    def _check_unkeyed(self, generators: tuple | None) -> None:
        """Warn (once per env) where a reset hook drew from torch's or NumPy's global generator: such draws are not
        keyed by the episode, so they differ between backends, workers and runs. ``generators``: both generators'
        states before the hooks; None once the env has warned (then nothing is copied or compared)."""
        if generators is None:
            return
        torch_state, numpy_state = generators
        if not torch.equal(torch_state, torch.random.get_rng_state()) or _numpy_global_state() != numpy_state:
            self._warned_unkeyed = True
            warnings.warn(f"{type(self).__name__}: _initial_state/_reset_scene drew from torch's or NumPy's global "
                          f"random generator; those draws are not keyed by the episode, so the episodes differ between "
                          f"make_collector's backends, worker splits and runs: draw from self._start_uniform / "
                          f"self._start_normal (the episode's keys) instead", RuntimeWarning, stacklevel=2)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape != (self.num_envs, self.n_dofs):
            raise ValueError(f"action: expected joint torques of shape [num_envs, n_dofs] = [{self.num_envs}, "
                             f"{self.n_dofs}] ({self.n_dofs} joints of {_robot_name(self.robot)}), got "
                             f"{list(action.shape)}")
        u = action.detach()
        u = (u if u.dtype == torch.float64 and u.device.type == "cpu" else u.to("cpu", torch.float64)).numpy()
        u = np.minimum(np.maximum(u, self._effort_low), self._effort)  # np.clip's result, without its Python wrapper
        self._qfrc[:, self._dof] = u
        # numpy state, changed in place through locals (an attribute assignment costs nn.Module's __setattr__)
        unstable, steps, warnings_seen = self._unstable, self._steps, self._warnings_seen
        frozen = unstable.any()  # frozen simulations are not stepped
        failed = None
        try:
            self.batch.step(np.flatnonzero(~unstable) if frozen else None, nstep=self.frame_skip, stage=_VEL)
        except SimulationError as error:
            failed = error.ids
        warnings = self._divergence_warnings()
        fresh = (warnings > warnings_seen) | ~(np.isfinite(self._qpos).all(1) & np.isfinite(self._qvel).all(1))
        if failed is not None:
            fresh[failed] = True
        if frozen:
            was_frozen = unstable.copy()
            fresh &= ~was_frozen
        warnings_seen[:] = warnings
        diverged = fresh.any()
        if diverged:
            self._freeze(np.flatnonzero(fresh))
            unstable |= fresh
            self._constant_observations()
        steps += 1
        self._used[:] = True
        if frozen or diverged:  # the clock of a frozen simulation goes on
            self._time[unstable] = steps[unstable] * self.dt
        obs = self._observe()
        reward = self._reward(obs, self._tensor(u))
        if not (isinstance(reward, torch.Tensor) and reward.dtype == self.dtype and reward.device == self.device):
            reward = self._as_reward(reward)
        if reward.shape != (self.num_envs,) and reward.shape != (self.num_envs, 1):
            raise ValueError(f"{type(self).__name__}._reward must return a tensor of shape [num_envs] = "
                             f"[{self.num_envs}] (or [{self.num_envs}, 1]), got shape {list(reward.shape)}")
        reward = reward.reshape(self.num_envs, 1)
        if frozen or diverged:  # a frozen simulation earns nothing, one that just diverged unstable_reward
            if frozen:
                reward = torch.where(self._as_mask(was_frozen[:, None]), torch.zeros_like(reward), reward)
            reward = torch.where(self._as_mask(fresh[:, None]), torch.full_like(reward, self.unstable_reward), reward)
        return self._tensordict(dict(obs.items()), {"reward": reward, **self._done_flags(obs)})

    def _as_reward(self, reward) -> torch.Tensor:
        """A task's reward that is not a tensor of the env's dtype on its device (a NumPy array, another dtype or
        device) as one; ValueError for anything that is no array of numbers."""
        if isinstance(reward, np.ndarray) or (isinstance(reward, torch.Tensor) and reward.dtype.is_floating_point):
            return torch.as_tensor(reward).to(device=self.device, dtype=self.dtype)
        raise ValueError(f"{type(self).__name__}._reward must return a floating tensor of shape [num_envs] = "
                         f"[{self.num_envs}], got {type(reward).__name__}"
                         f"{f' of {reward.dtype}' if isinstance(reward, torch.Tensor) else ''}")

    def _step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """TorchRL's ``step_and_maybe_reset`` (``step``, ``step_mdp``, the reset of the rows that are done), where the
        generic ``step`` has nothing to do but set ``"next"``: a TensorDict on the env's device with neither a
        partial-step mask ``"_step"`` nor a preset ``"next"`` gets ``_step``'s output (built on the env's batch size and
        device) as ``"next"`` unvalidated; anything else, and an env with type checks or post-``step_mdp`` hooks, goes
        through TorchRL's own."""
        if (type(tensordict) is not TensorDict or tensordict.device != self.device or self.run_type_checks
                or "_step" in tensordict.keys() or "next" in tensordict.keys() or self._post_step_mdp_hooks is not None
                or self.__dict__.get("_torchrl_native_autoreset", False)):
            return super()._step_and_maybe_reset(tensordict)
        self._assert_tensordict_shape(tensordict)
        tensordict._set_str("next", self._step(tensordict), validated=True, inplace=False)
        return tensordict, self.maybe_reset(self._step_mdp(tensordict))

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        """TorchRL's completion of a step's output (reward reshaped to its spec, missing done flags filled in) finds
        nothing to do here: ``_step`` writes the reward ``[N, 1]`` and all three done flags. Skipped, unless
        ``run_type_checks`` asks for TorchRL's checks."""
        return super()._step_proc_data(next_tensordict_out) if self.run_type_checks else next_tensordict_out

    @property
    def _step_mdp(self):
        """TorchRL's move to the next step's root (``step_mdp``: the root's entries less ``"next"``, the reward, the done
        flags and ``"_reset"``, nested ones shallow-copied, then ``"next"``'s observations and done flags), in one pass
        over this env's flat keys: TorchRL's own walks a key tree per entry, which costs more than the step's
        observations. An env with nested observation, done or state keys keeps TorchRL's."""
        step_mdp = self._cache.get("flat_step_mdp")
        if step_mdp is None:
            carried = [*self._observation_keys_step_mdp, *self._done_keys_step_mdp]
            step_mdp = super()._step_mdp
            if all(isinstance(key, str) for key in carried) and not self._state_keys_step_mdp:
                dropped = frozenset(["next", "_reset", *self._reward_keys_step_mdp, *self._done_keys_step_mdp])
                step_mdp = _FlatStepMDP(frozenset(carried), dropped, step_mdp)
            self._cache["flat_step_mdp"] = step_mdp
        return step_mdp

    def _as_mask(self, flags: np.ndarray) -> torch.Tensor:
        mask = torch.from_numpy(flags)
        return mask if self._numpy_native else mask.to(self.device)

    def _freeze(self, ids: np.ndarray) -> None:
        """Reset the diverged simulations ``ids`` to the model's defaults, where they stay."""
        self.batch.reset(ids, stage=_VEL)
        self._warnings_seen[ids] = self._divergence_warnings()[ids]
