"""A task nobody here wrote: a user's BatchedMujocoEnv subclass with its own reset distribution, reward, extra
observations and scene element, learned with the library's pieces at their defaults on both collector backends.

Each defect the audit found has a test that failed before its fix: task observations that alias the task's own
state (recorded episodes rewritten by the next reset or step), hooks whose outputs were of another dtype, shape or
type (silently kept, or an error from deep inside torch/TorchRL), and reset hooks drawing from the global generators
(episodes that differ between backends, without a word).
"""

import functools
import multiprocessing
import warnings

import mujoco
import numpy as np
import pytest
import torch
from torchrl.data import Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mpskills.collect import make_collector
from mpskills.control import ComputedTorqueController
from mpskills.learning import ENAC
from mpskills.policies import DMPPolicy, GaussianSearch, load_skill, steady_state_std
from mpskills.primitives import DMP
from mpskills.random import STREAM_SCENE, episode_keys, keyed_uniform
from mpskills.sim import BatchedMujocoEnv, home_configuration, register_task
from mpskills.sim import registry

N, HORIZON = 4, 5


def _zeros(env):
    return lambda td: td.set("action", torch.zeros(env.num_envs, env.n_dofs, dtype=env.dtype))


class ReachTarget(BatchedMujocoEnv):
    """Reach a target drawn per episode around the home position (the episode's keyed scene stream), with an obstacle
    penalty; the target is kept in an attribute changed in place at every reset and returned as it is (no copy)."""

    def __init__(self, robot, num_envs=1, *, radius=0.1, obstacle=(0.5, 0.0, 0.3), **kwargs):
        self.radius, self.obstacle = radius, torch.tensor(obstacle, dtype=torch.float64)
        kwargs.setdefault("q0", home_configuration(robot))
        super().__init__(robot, num_envs, **kwargs)

    def _setup_task(self):
        self.center = self._ee_position_at(self.q0)
        self.target = self.center.repeat(self.num_envs, 1)

    def _reset_scene(self, ids):
        self.target[ids] = self.center + (2 * self._start_uniform(ids, 3) - 1) * self.radius

    def _task_observation_spec(self):
        return {"target": Unbounded((self.num_envs, 3), dtype=self.dtype, device=self.device)}

    def _task_observations(self):
        return {"target": self.target}

    def _reward(self, obs, action):
        distance = (obs["ee_pos"] - obs["target"]).square().sum(-1)
        penalty = (0.05 - (obs["ee_pos"] - self.obstacle).norm(dim=-1)).clamp(min=0)
        return -(distance + 10.0 * penalty + 1e-3 * action.square().sum(-1)) * self.dt


def _expected_targets(env, episodes, seed=None):
    """The targets of ``episodes`` (of key seed ``seed``, default the env's) by the documented draw, independent of
    the env's reset: ``center + (2 u - 1) radius``."""
    u = keyed_uniform(episode_keys(env.episode_seed if seed is None else seed, episodes), (3,), STREAM_SCENE)
    return env.center + (2 * u - 1) * env.radius


def test_task_observation_of_an_attribute_changed_at_reset_records_each_episode_own(planar3):
    """Two episodes per row: the first episode's recorded target is its own, not the second's (before the fix every
    step held the env's attribute itself, and the reset between the episodes rewrote the first's: 0.17 m off)."""
    env = ReachTarget(planar3, N, horizon=HORIZON, seed=3)
    out = env.rollout(2 * HORIZON, _zeros(env), break_when_any_done=False)
    for k in (0, HORIZON):
        expected = _expected_targets(env, out["episode"][:, k, 0])
        assert torch.equal(out["target"][:, k], expected)
        assert torch.equal(out["next", "target"][:, k + HORIZON - 1], expected)
    assert not torch.equal(out["target"][:, 0], out["target"][:, HORIZON])


class _StateView(BatchedMujocoEnv):
    """An extra observation that is a view of MuJoCo's live state (basic slicing: no copy)."""

    def _task_observation_spec(self):
        return {"q_view": Unbounded((self.num_envs, self.n_dofs), dtype=self.dtype, device=self.device)}

    def _task_observations(self):
        return {"q_view": self._tensor(self._qpos[:, : self.n_dofs])}

    def _reward(self, obs, action):
        return torch.zeros(self.num_envs, dtype=self.dtype)


def test_task_observation_that_views_the_simulation_state_is_a_snapshot(planar3):
    """The view's recorded values are those of its step: equal to ``"q"`` at every step (before the fix all steps
    showed the state after the last one)."""
    env = _StateView(planar3, 2, horizon=6, seed=0)
    torques = torch.tensor([[5.0, -3.0, 1.0], [-2.0, 4.0, 2.0]], dtype=torch.float64)
    out = env.rollout(6, lambda td: td.set("action", torques), break_when_any_done=False)
    assert torch.equal(out["q_view"], out["q"]) and torch.equal(out["next", "q_view"], out["next", "q"])
    assert not torch.equal(out["q"][:, 0], out["q"][:, -1])


def test_fresh_task_observations_are_not_copied_after_the_first(planar3):
    """The snapshot costs nothing for a hook that returns new tensors: from the second observation on they are the
    step's own (the first is cloned, there is nothing yet to compare it with)."""
    returned = []

    class Fresh(_StateView):
        def _task_observations(self):
            returned.append(self._tensor(self._qpos[:, : self.n_dofs].copy()))
            return {"q_view": returned[-1]}

    env = Fresh(planar3, 2, horizon=3, seed=0)
    td = env.reset()
    assert td["q_view"] is not returned[0] and torch.equal(td["q_view"], returned[0])
    td = env.step(_zeros(env)(td))
    assert td["next", "q_view"] is returned[1]


class _Hooks(BatchedMujocoEnv):
    """A task whose hooks return what the test sets in ``hook`` (keyword -> value maker)."""

    def __init__(self, robot, hooks, **kwargs):
        self.hooks = hooks
        super().__init__(robot, N, horizon=3, seed=0, **kwargs)

    def _task_observation_spec(self):
        spec = {"extra": Unbounded((self.num_envs, 1), dtype=self.dtype, device=self.device)}
        return self.hooks.get("spec", lambda env: spec)(self)

    def _task_observations(self):
        return self.hooks.get("obs", lambda env: {"extra": torch.zeros(N, 1, dtype=torch.float64)})(self)

    def _reward(self, obs, action):
        return self.hooks.get("reward", lambda env: torch.zeros(N, dtype=torch.float64))(self)

    def _terminated(self, obs):
        return self.hooks.get("terminated", lambda env: torch.zeros(N, dtype=torch.bool))(self)

    def _initial_state(self, ids):
        if "initial" in self.hooks:
            return self.hooks["initial"](self)
        return super()._initial_state(ids)


BAD_HOOKS = {
    # before the fix: RuntimeError "shape '[4, 1]' is invalid for input of size 12"
    "reward of shape [N, 3]": ({"reward": lambda env: torch.zeros(N, 3, dtype=torch.float64)},
                               r"_reward must return a tensor of shape \[num_envs\] = \[4\] \(or \[4, 1\]\), got "
                               r"shape \[4, 3\]"),
    # before: AttributeError "'float' object has no attribute 'reshape'"
    "reward a float": ({"reward": lambda env: 1.0}, r"_reward must return a floating tensor .* got float"),
    # before: NotImplementedError "bitwise_or_cpu" not implemented for 'Float'
    "terminated float": ({"terminated": lambda env: torch.zeros(N)},
                         r"_terminated must return a bool tensor of shape \[num_envs\] = \[4\], got Tensor of "
                         r"torch.float32"),
    # before: no error, a float32 observation under a float64 spec
    "observation float32": ({"obs": lambda env: {"extra": torch.zeros(N, 1)}},
                            r"\['extra'\]: expected shape \[4, 1\] and torch.float64 .* got shape \[4, 1\] and "
                            r"torch.float32"),
    # before: no error, an observation [N] under a spec [N, 1]
    "observation [N]": ({"obs": lambda env: {"extra": torch.zeros(N, dtype=torch.float64)}},
                        r"\['extra'\]: expected shape \[4, 1\].* got shape \[4\]"),
    # before: no error (a collector filled the missing key with zeros)
    "observation missing": ({"obs": lambda env: {}}, r"the keys \['extra'\] of _task_observation_spec are missing"),
    # before: TorchRL's "The shapes of the spec UnboundedContinuous and the Composite mismatch", naming no key
    "spec without N": ({"spec": lambda env: {"extra": Unbounded((1,), dtype=torch.float64)}},
                       r"_task_observation_spec\(\)\['extra'\]: the shape must lead with num_envs = 4, got \[1\]"),
    # before: "too many values to unpack (expected 2)"
    "initial state q only": ({"initial": lambda env: env.q0.repeat(N, 1)},
                             r"_initial_state must return a pair \(q, qd\) of \[n, n_dofs\] = \[4, 3\]"),
    # before: numpy's broadcast error, naming neither the hook nor q
    "initial state of 2 joints": ({"initial": lambda env: (torch.zeros(N, 2), torch.zeros(N, 3))},
                                  r"_initial_state: q must be \[n, n_dofs\] = \[4, 3\] .* got shape \[4, 2\]"),
}


@pytest.mark.parametrize("case", sorted(BAD_HOOKS))
def test_a_hook_output_of_the_wrong_kind_is_refused_naming_the_hook(planar3, case):
    hooks, message = BAD_HOOKS[case]
    with pytest.raises(ValueError, match=message):
        env = _Hooks(planar3, hooks)
        env.rollout(3, _zeros(env), break_when_any_done=False)


def test_hook_outputs_of_another_dtype_or_kind_are_converted(planar3):
    """A float32 reward becomes the env's float64 (before: a float32 reward in a rollout, float64 in a collector's
    buffer), a NumPy reward and a NumPy start state are taken (before: ``AttributeError: 'numpy.ndarray' object has
    no attribute 'numpy'``); the values are those of the float64 computation."""
    reference = _Hooks(planar3, {"reward": lambda env: -env._tensor(env._qpos[:, :3].copy()).square().sum(-1)})
    expected = reference.rollout(3, _zeros(reference), break_when_any_done=False)
    hooks = {"reward": lambda env: -torch.from_numpy(env._qpos[:, :3].copy()).float().square().sum(-1),
             "initial": lambda env: (np.tile(env.q0.numpy(), (N, 1)), np.zeros((N, 3)))}
    env = _Hooks(planar3, hooks)
    out = env.rollout(3, _zeros(env), break_when_any_done=False)
    assert out["next", "reward"].dtype == torch.float64 and out["next", "reward"].shape == (N, 3, 1)
    torch.testing.assert_close(out["next", "reward"], expected["next", "reward"], rtol=1e-6, atol=0)
    assert torch.equal(out["next", "q"], expected["next", "q"])
    numpy_reward = _Hooks(planar3, {"reward": lambda env: -np.square(env._qpos[:, :3]).sum(-1)})
    got = numpy_reward.rollout(3, _zeros(numpy_reward), break_when_any_done=False)["next", "reward"]
    assert torch.equal(got, expected["next", "reward"])


class _Unkeyed(ReachTarget):
    """The target drawn from torch's global generator: not a function of the episode."""

    def _reset_scene(self, ids):
        self.target[ids] = self.center + (2 * torch.rand(len(ids), 3, dtype=torch.float64) - 1) * self.radius


class _UnkeyedNumpy(ReachTarget):
    def _reset_scene(self, ids):
        self.target[ids] = self.center + torch.from_numpy(np.random.uniform(-1, 1, (len(ids), 3))) * self.radius


@pytest.mark.parametrize("cls", [_Unkeyed, _UnkeyedNumpy])
def test_a_reset_hook_drawing_from_a_global_generator_warns_once(planar3, cls):
    """Two envs of the same seed give different targets (the draws are not keyed), and the env says so once; the
    keyed task does not warn. Before the fix: silence. NumPy's generator is advanced first, so that the hook's draw
    moves only its position in the MT19937 key (not the key itself)."""
    np.random.seed(0)
    np.random.uniform()
    with pytest.warns(RuntimeWarning, match=r"drew from torch's or NumPy's global random generator") as record:
        first = cls(planar3, N, horizon=HORIZON, seed=0)
        targets = first.reset()["target"]
        first.reset()
    assert len(record) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert not torch.equal(targets, cls(planar3, N, horizon=HORIZON, seed=0).reset()["target"])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        env = ReachTarget(planar3, N, horizon=HORIZON, seed=0)
        env.reset()
        env.reset()


# ---------------------------------------------------------------------------------------------- a scene element
class PushBox(BatchedMujocoEnv):
    """A free box dropped onto a table in front of the arm (added to the robot's ``mujoco.MjSpec``, ``_robot_spec``),
    moved at every reset by a keyed offset; the reward pulls it to a goal site."""

    def __init__(self, robot, num_envs=1, *, box_noise=0.02, **kwargs):
        self.box_noise = box_noise
        kwargs.setdefault("q0", home_configuration(robot))
        super().__init__(robot, num_envs, **kwargs)

    def _build_model(self):
        spec = self._robot_spec()
        table = spec.worldbody.add_body(name="table", pos=[0.8, 0.0, 0.1])
        table.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.3, 0.3, 0.02])
        box = spec.worldbody.add_body(name="box", pos=[0.8, 0.0, 0.16])  # 1 cm above the table: it falls
        box.mass, box.inertia = 0.2, [1.2e-4, 1.2e-4, 1.2e-4]  # the URDF's compiler does not infer it from geoms
        box.add_freejoint(name="box")
        box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03])
        spec.worldbody.add_site(name="goal", pos=[1.0, 0.0, 0.15])
        return spec.compile()

    def _setup_task(self):
        joint = self.model.joint("box")
        self._box_q = int(joint.qposadr[0])
        self._box_home = self.model.qpos0[self._box_q:self._box_q + 7].copy()
        self.goal = torch.from_numpy(self.model.site("goal").pos.copy())

    def _reset_scene(self, ids):
        offset = (2 * self._start_uniform(ids, 2) - 1).numpy() * self.box_noise
        self._qpos[ids, self._box_q:self._box_q + 7] = self._box_home
        self._qpos[ids, self._box_q:self._box_q + 2] += offset

    def _task_observation_spec(self):
        return {"box_pos": Unbounded((self.num_envs, 3), dtype=self.dtype, device=self.device)}

    def _task_observations(self):
        return {"box_pos": self._tensor(self._qpos[:, self._box_q:self._box_q + 3])}  # a view, not a copy

    def _reward(self, obs, action):
        return -(obs["box_pos"] - self.goal).square().sum(-1) * self.dt


def test_a_scene_element_of_the_users_own(planar3):
    """The box starts at its keyed offset and falls onto the table: its recorded heights are MuJoCo's own step by
    step (before the snapshot fix every step showed the last one), and the episode is the same in a second env."""
    env = PushBox(planar3, N, horizon=8, seed=1)
    out = env.rollout(8, _zeros(env), break_when_any_done=False)
    offset = (2 * keyed_uniform(episode_keys(1, torch.arange(N)), (2,), STREAM_SCENE) - 1) * 0.02
    assert torch.equal(out["box_pos"][:, 0, :2], torch.tensor([0.8, 0.0], dtype=torch.float64) + offset)
    data = mujoco.MjData(env.model)  # the reference: row 0's start stepped by MuJoCo alone, zero torques
    data.qpos[: env.n_dofs] = out["q"][0, 0].numpy()
    data.qpos[env._box_q:env._box_q + 3] = out["box_pos"][0, 0].numpy()
    mujoco.mj_forward(env.model, data)
    heights = []
    for _ in range(8):
        mujoco.mj_step(env.model, data, nstep=env.frame_skip)
        heights.append(data.qpos[env._box_q + 2])
    torch.testing.assert_close(out["next", "box_pos"][0, :, 2], torch.tensor(heights, dtype=torch.float64),
                               rtol=0, atol=1e-12)
    assert out["next", "box_pos"][0, :, 2].unique().numel() == 8  # it falls onto the table and bounces
    again = PushBox(planar3, N, horizon=8, seed=1).rollout(8, _zeros(env), break_when_any_done=False)
    assert torch.equal(again["next", "box_pos"], out["next", "box_pos"])


class _PlainSpecBox(PushBox):
    """The same scene built from ``MjSpec.from_file(robot.urdf_path)``, as the shipped scenes start."""

    def _build_model(self):
        spec = mujoco.MjSpec.from_file(str(self.robot.urdf_path))
        spec.worldbody.add_body(name="table", pos=[0.8, 0.0, 0.1]).add_geom(type=mujoco.mjtGeom.mjGEOM_BOX,
                                                                            size=[0.3, 0.3, 0.02])
        box = spec.worldbody.add_body(name="box", pos=[0.8, 0.0, 0.16])
        box.mass, box.inertia = 0.2, [1.2e-4, 1.2e-4, 1.2e-4]
        box.add_freejoint(name="box")
        box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03])
        spec.worldbody.add_site(name="goal", pos=[1.0, 0.0, 0.15])
        return spec.compile()


def _robot_contacts(env):
    """Contacts between two of the robot's bodies at the start of row 0 (MuJoCo's own collision pass)."""
    env.reset()
    data = mujoco.MjData(env.model)
    data.qpos[:] = env._qpos[0]
    mujoco.mj_forward(env.model, data)
    robot = {env.model.body(name).id for name in ("base_link", "link1", "link2", "link3")}
    bodies = [(env.model.geom_bodyid[c.geom1], env.model.geom_bodyid[c.geom2]) for c in data.contact[: data.ncon]]
    return [pair for pair in bodies if set(pair) <= robot]


def test_a_scene_missing_the_robots_contact_exclusions_warns(planar3):
    """A scene started from the bare URDF lets planar3's base and first link touch at the home configuration (one
    contact the robot's own model excludes) and now says so; ``_robot_spec`` keeps the exclusions (no contact, as in
    ``robot.mj_model``), and the shipped scenes, whose arm geoms do not collide, do not warn."""
    with pytest.warns(RuntimeWarning, match=r"lacks the robot model's contact exclusions \[\('base_link', 'link1'\)\]"):
        plain = _PlainSpecBox(planar3, 1, seed=0)
    assert len(_robot_contacts(plain)) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert _robot_contacts(PushBox(planar3, 1, seed=0)) == []
        from mpskills.sim import make_env
        for task in ("tball", "ball_in_cup"):
            make_env(task, robot="arm7")


# ---------------------------------------------------------------------------------------------- end to end
def _reach_env(robot, num_envs, **kwargs):
    return ReachTarget(robot, num_envs, horizon=20, dynamics_observations=True, init_noise=0.02, **kwargs)


def _skill(env):
    """A DMP imitated from a minimum-jerk demonstration, a computed-torque controller, a GaussianSearch, at defaults."""
    s = torch.linspace(0, 1, env.horizon, dtype=torch.float64)[:, None]
    demo = env.q0 + (10 * s**3 - 15 * s**4 + 6 * s**5) * torch.tensor([0.3, -0.4, 0.2], dtype=torch.float64)
    dmp = DMP.from_demonstration(demo, env.dt, n_basis=6)
    search = GaussianSearch(dmp.get_parameters(), steady_state_std(dmp, 0.05))
    return DMPPolicy(dmp, ComputedTorqueController(env.robot), env.dt, env.horizon, search=search, dynamics="sim")


@pytest.fixture
def forkserver():
    previous = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method("forkserver", force=True)
    yield
    multiprocessing.set_start_method(previous, force=True)


def test_a_users_task_learns_on_both_backends_and_replays_from_its_skill_file(planar3, forkserver, tmp_path):
    """make_collector's local (one env of 8) and multiprocess (2 workers of 4) backends give the same episodes
    (draws, episode numbers and the task's own keyed target bitwise; dynamics to 1e-9, the documented cross-split
    rounding) through two ENAC updates at its defaults; the saved skill replays from its file with its mean return."""
    env = _reach_env(planar3, 8)
    runs = {}
    for backend, num_envs in (("local", 8), ("multiprocess", 4)):
        policy = _skill(env)
        learner = ENAC(policy.search)
        collector = make_collector(functools.partial(_reach_env, planar3, num_envs), policy, 8, backend=backend,
                                   total_batches=2, seed=5, num_workers=2)
        batches = []
        try:
            for batch in collector:
                batches.append(batch.clone())
                learner.update(batch)
        finally:
            collector.shutdown()
        runs[backend] = batches, policy
    (local, policy), (spread, _) = runs["local"], runs["multiprocess"]
    for t, (a, b) in enumerate(zip(local, spread, strict=True)):
        assert a["episode"][:, 0, 0].tolist() == list(range(8 * t, 8 * t + 8))
        for key in ("theta", "episode", "episode_key", "target"):
            assert torch.equal(a[key], b[key]), key
        assert torch.equal(a["target"][:, 0], _expected_targets(env, a["episode"][:, 0, 0], seed=5))
        for key in ("q", ("next", "q"), "action", ("next", "reward")):
            torch.testing.assert_close(a[key], b[key], rtol=1e-9, atol=1e-9)
    assert not torch.equal(policy.search.mean, _skill(env).search.mean)  # the updates moved the mean

    register_task("custom_reach_test", ReachTarget)
    try:
        path = policy.save(tmp_path / "reach.pt", task="custom_reach_test",
                           env_kwargs={"horizon": 20, "dynamics_observations": True, "init_noise": 0.02})
        skill = load_skill(path)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            replay = skill.make_env(num_envs=3, seed=9).rollout(20, skill.policy)["next", "reward"].sum(1)
            direct = _reach_env(planar3, 3, seed=9).rollout(20, policy)["next", "reward"].sum(1)
        assert torch.equal(replay, direct)
    finally:
        registry._TASKS.pop("custom_reach_test", None)
