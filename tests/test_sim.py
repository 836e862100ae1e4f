"""BatchedMujocoEnv and the tasks: specs, physics against hand-stepped MuJoCo, instability, resets, seeding."""

import math
import warnings

import mujoco
import numpy as np
import pytest
import torch
from mujoco.batch import Batch
from torchrl.envs.utils import check_env_specs

from mpskills.random import episode_keys
from mpskills.robots import Robot
from mpskills.sim import BatchedMujocoEnv, Figure8Task, ViaPointTask, available_tasks, make_env, register_task


@pytest.fixture(scope="module")
def robots():
    return {name: Robot.load(name) for name in ("planar3", "arm7")}


def _zeros(env):
    return lambda td: td.set("action", torch.zeros(env.num_envs, env.n_dofs, dtype=env.dtype))


@pytest.mark.parametrize("task", ["via_point", "figure8"])
@pytest.mark.parametrize("robot", ["planar3", "arm7"])
def test_check_env_specs(robots, task, robot):
    env = make_env(task, robot=robots[robot], num_envs=3, horizon=6, seed=0)
    check_env_specs(env)
    td = env.rollout(env.horizon, break_when_any_done=False)
    assert td.shape == (3, 6)
    assert td["next", "truncated"][:, -1].all() and not td["next", "done"][:, :-1].any()


def test_registry(robots):
    assert {"via_point", "figure8"} <= set(available_tasks())
    with pytest.raises(ValueError, match="task must be one of"):
        make_env("juggling", robot=robots["planar3"])
    with pytest.raises(ValueError, match="subclass of BatchedMujocoEnv"):
        register_task("bad", dict)
    with pytest.raises(ValueError, match="already registered"):
        register_task("via_point", Figure8Task)
    with pytest.raises(ValueError, match="num_envs must be a positive int"):
        make_env("via_point", robot=robots["planar3"], num_envs=0)


def test_zero_torque_rollout_matches_hand_stepped_mujoco(robots):
    """Every observation equals a plain MjData stepped with mj_step from the same initial state, to 1e-9."""
    robot = robots["arm7"]
    env = ViaPointTask(robot, num_envs=2, horizon=40, frame_skip=3, init_noise=0.2, seed=1)
    start = env.reset()
    out = env.rollout(40, _zeros(env), break_when_any_done=False, auto_reset=False, tensordict=start)
    model, ee = robot.mj_model, robot.mj_model.body(robot.ee_link).id
    for i in range(env.num_envs):  # the reference: one MjData per simulation
        data = mujoco.MjData(model)
        data.qpos[:] = start["q"][i].numpy()
        for k in range(40):
            for _ in range(3):
                mujoco.mj_step(model, data)
            mujoco.mj_forward(model, data)
            velocity = np.zeros(6)
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, ee, velocity, 0)
            step = out[i, k]["next"]
            np.testing.assert_allclose(step["q"].numpy(), data.qpos, rtol=0, atol=1e-9)
            np.testing.assert_allclose(step["qd"].numpy(), data.qvel, rtol=0, atol=1e-9)
            np.testing.assert_allclose(step["ee_pos"].numpy(), data.xpos[ee], rtol=0, atol=1e-9)
            np.testing.assert_allclose(step["ee_vel"].numpy(), velocity[3:], rtol=0, atol=1e-9)
            assert step["time"].item() == pytest.approx(data.time, abs=1e-12)


def test_observations_agree_with_robot_model(robots):
    """ee_pos/ee_vel are the torch model's FK and J q' (pytorch-kinematics vs MuJoCo)."""
    robot = robots["planar3"]
    env = ViaPointTask(robot, num_envs=4, init_noise=0.3, seed=0)
    td = env.rollout(5, break_when_any_done=False)["next"][:, -1]
    pos, _ = robot.forward_kinematics(td["q"])
    ee_vel = (robot.jacobian(td["q"])[:, :3] @ td["qd"].unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(td["ee_pos"], pos, atol=1e-9, rtol=0)
    torch.testing.assert_close(td["ee_vel"], ee_vel, atol=1e-9, rtol=0)


def test_actions_are_clipped_to_effort_limits(robots):
    env = ViaPointTask(robots["planar3"], num_envs=2, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([[1e3, -1e3, 5.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    env.step(td)
    applied = env.batch.bind("qfrc_applied")[0]
    np.testing.assert_allclose(applied, [40.0, -25.0, 5.0])


@pytest.fixture
def in_tmp_path(tmp_path, monkeypatch):
    """Run in a temporary directory: MuJoCo logs its instability warnings to ./MUJOCO_LOG.TXT."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_unstable_simulation_is_flagged_and_the_batch_goes_on(in_tmp_path):
    """A huge torque on simulation 1 ends its episode (flag, penalty, frozen); 0 and 2 run on unchanged."""
    robot = Robot.load("planar3")
    robot.effort_limits = torch.full((3,), 1e30, dtype=torch.float64)  # motors strong enough to blow up
    env = ViaPointTask(robot, num_envs=3, horizon=8, seed=0, unstable_reward=-5e3)
    reference = ViaPointTask(Robot.load("planar3"), num_envs=3, horizon=8, seed=0)

    def policy(td):
        action = torch.zeros(3, 3, dtype=torch.float64)
        action[1] = 1e30 * (torch.round(td["time"][1] / env.dt) == 2)
        return td.set("action", action)

    out = env.rollout(8, policy, break_when_any_done=False)
    expected = reference.rollout(8, _zeros(reference), break_when_any_done=False)
    unstable = out["next", "unstable"].squeeze(-1)
    assert unstable[1].tolist() == [False, False, True, True, True, True, True, True]
    assert not unstable[[0, 2]].any()
    reward = out["next", "reward"].squeeze(-1)
    assert reward[1, 2] == -5e3 and (reward[1, 3:] == 0).all()
    assert torch.isfinite(out["next", "q"]).all()
    torch.testing.assert_close(out["next", "time"][1], expected["next", "time"][1])  # its clock goes on
    torch.testing.assert_close(out["next", "q"][[0, 2]], expected["next", "q"][[0, 2]], rtol=0, atol=0)
    assert out["next", "truncated"][:, -1].all()
    env.reset()
    assert not env.reset()["unstable"].any()


def test_non_finite_action_is_unstable(robots, in_tmp_path):
    env = ViaPointTask(robots["planar3"], num_envs=2, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([[0.0, math.nan, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    step = env.step(td)["next"]
    assert step["unstable"].squeeze(-1).tolist() == [True, False]
    assert step["reward"][0].item() == env.unstable_reward


def test_partial_reset(robots):
    env = ViaPointTask(robots["planar3"], num_envs=3, init_noise=0.1, seed=0)
    td = env.rollout(4, break_when_any_done=False)[:, -1]["next"]
    mask = torch.tensor([[False], [True], [False]])
    reset = env.reset(td.clone().set("_reset", mask))
    assert reset["time"].squeeze(-1).tolist() == pytest.approx([4 * env.dt, 0.0, 4 * env.dt])
    torch.testing.assert_close(reset["q"][[0, 2]], td["q"][[0, 2]])
    assert env.step_count.tolist() == [4, 0, 4]


def test_seeded_resets_are_reproducible(robots):
    make = lambda seed: ViaPointTask(robots["arm7"], num_envs=4, init_noise=0.1, seed=seed)  # noqa: E731
    a, b, c = make(3).reset()["q"], make(3).reset()["q"], make(4).reset()["q"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)
    env = make(3)
    env.set_seed(7)
    first = env.reset()["q"]
    env.set_seed(7)
    torch.testing.assert_close(env.reset()["q"], first, rtol=0, atol=0)


def test_via_point_reward(robots):
    """r_k = -c_u |u|^2 dt, minus c_p |x - p|^2 at the via step and c_g (|x - g|^2 + c_v |x'|^2) at the last."""
    env = ViaPointTask(robots["planar3"], num_envs=2, horizon=10, via_time=0.05, seed=0)
    assert env.via_step == 5
    u = torch.tensor([[1.0, 2.0, 3.0], [0.0, -1.0, 0.5]], dtype=torch.float64)
    out = env.rollout(10, lambda td: td.set("action", u), break_when_any_done=False)["next"]
    effort = -env.c_u * u.square().sum(-1) * env.dt
    reward = out["reward"].squeeze(-1)
    torch.testing.assert_close(reward[:, 0], effort)
    via = (out["ee_pos"][:, 4] - env.via_point).square().sum(-1)
    torch.testing.assert_close(reward[:, 4], effort - env.c_p * via)
    goal = (out["ee_pos"][:, 9] - env.goal).square().sum(-1) + env.c_v * out["ee_vel"][:, 9].square().sum(-1)
    torch.testing.assert_close(reward[:, 9], effort - env.c_g * goal)
    with pytest.raises(ValueError, match="via_time"):
        ViaPointTask(robots["planar3"], horizon=10, via_time=1.0)
    with pytest.raises(ValueError, match="effort"):
        ViaPointTask(robots["planar3"], effort="jerk")


def test_via_point_acceleration_effort(robots):
    """effort="acceleration": -c_u |q''|^2 dt with q'' MuJoCo's acceleration in the step's last substep."""
    robot = robots["planar3"]
    env = ViaPointTask(robot, num_envs=1, horizon=3, effort="acceleration", c_p=0, c_g=0, seed=0)
    out = env.rollout(2, _zeros(env), break_when_any_done=False)["next"]
    data = mujoco.MjData(robot.mj_model)
    data.qpos[:] = env.q0.numpy()
    for k in range(2):
        for _ in range(env.frame_skip):
            mujoco.mj_step(robot.mj_model, data)
        expected = -env.c_u * np.square(data.qacc).sum() * env.dt
        assert out["reward"][0, k].item() == pytest.approx(expected, rel=1e-9)


def test_figure8_reference_and_reward(robots):
    env = Figure8Task(robots["arm7"], num_envs=2, amplitude=0.08, period=1.0, plane=("y", "z"), seed=0)
    assert env.horizon == round(1.0 / env.dt)
    t = torch.linspace(0, 1, 101, dtype=torch.float64)
    x, xd, xdd = env.reference(t)
    torch.testing.assert_close(x[0], env.center)
    torch.testing.assert_close(x[50], env.center)  # the crossing of the 8
    assert (x[:, 0] == env.center[0]).all()  # stays in the y-z plane
    jac = torch.func.vmap(torch.func.jacrev(lambda s: env.reference(s)[0]))(t)
    torch.testing.assert_close(jac, xd, atol=1e-10, rtol=0)
    hess = torch.func.vmap(torch.func.jacrev(lambda s: env.reference(s)[1]))(t)
    torch.testing.assert_close(hess, xdd, atol=1e-9, rtol=0)
    out = env.rollout(3, _zeros(env), break_when_any_done=False)["next"]
    ref, _, _ = env.reference(out["time"].squeeze(-1))
    torch.testing.assert_close(out["x_ref"], ref)
    expected = -env.c_x * (out["ee_pos"] - ref).square().sum(-1) * env.dt
    torch.testing.assert_close(out["reward"].squeeze(-1), expected)
    with pytest.raises(ValueError, match="plane"):
        Figure8Task(robots["arm7"], plane=("x", "x"))


@pytest.mark.parametrize("task", ["via_point", "figure8"])
def test_a_singular_default_start_warns(robots, tmp_path, task):
    """A robot without a home configuration starts the task-space tasks at q = 0; where that is a singular
    configuration of the end effector (planar3 under another name: stretched out), the env says so, as MuJoCo's
    own Jacobian there shows (rank 1 against 2); a given q0 and the shipped robots' home configurations do not."""
    urdf = tmp_path / "myarm.urdf"
    urdf.write_text(robots["planar3"].urdf_path.read_text().replace('<robot name="planar3"', '<robot name="myarm"', 1))
    model = Robot.load(urdf).mj_model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    jac = np.zeros((3, model.nv))
    mujoco.mj_jacBody(model, data, jac, None, model.body(Robot.load(urdf).ee_link).id)
    assert np.linalg.matrix_rank(jac, tol=1e-9) == 1
    with pytest.warns(RuntimeWarning, match="rank 1 there, 2 elsewhere") as caught:
        make_env(task, robot=str(urdf))
    assert caught[0].filename == __file__  # attributed to the caller of make_env
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_env(task, robot=str(urdf), q0=[-0.6, 1.2, 0.6])
        make_env(task, robot=robots["planar3"])
        make_env(task, robot=robots["arm7"])


def test_subclass_extension_points(robots):
    """A task written only through the documented hooks: a custom reset distribution and reward."""

    class Hold(BatchedMujocoEnv):
        def _initial_state(self, ids):
            q = torch.full((len(ids), self.n_dofs), 0.25, dtype=torch.float64)
            return q, torch.zeros_like(q)

        def _reward(self, obs, action):
            return -(obs["q"] - 0.25).square().sum(-1)

    env = Hold(robots["planar3"], num_envs=2, horizon=3)
    check_env_specs(env)
    assert (env.reset()["q"] == 0.25).all()
    with pytest.raises(NotImplementedError, match="_reward"):
        BatchedMujocoEnv(robots["planar3"], num_envs=1).rollout(1)
    with pytest.raises(ValueError, match="q0"):
        Hold(robots["planar3"], q0=[0.0, 1.0])


def test_a_start_state_that_is_not_finite_is_refused_at_the_reset(robots):
    """``mujoco.batch`` replaces a NaN state by the model's defaults at the forward pass (a warning, nothing else), so an
    episode from a broken reset distribution ran from the default configuration unflagged; the env refuses it instead."""

    class BadStart(ViaPointTask):
        def _initial_state(self, ids):
            q, qd = super()._initial_state(ids)
            q[ids == 1] = math.nan
            return q, qd

    robot = robots["planar3"]
    batch = Batch(robot.mj_model, 2, nthread=1, persistent=True)
    qpos = batch.bind("qpos")
    qpos[1] = math.nan
    batch.forward(None, stage=mujoco.mjtStage.mjSTAGE_VEL)  # the silent replacement the check prevents
    assert np.array_equal(qpos[1], robot.mj_model.qpos0) and batch.warning[1, mujoco.mjtWarning.mjWARN_BADQPOS, 1] == 1
    env = BadStart(robot, num_envs=3, seed=0)
    with pytest.raises(ValueError, match=r"reset: the start state of rows \[1\] is not finite"):
        env.reset()


def test_timestep_and_frame_skip(robots):
    """dt = frame_skip * timestep; the env's scene is a copy, so the robot's own model keeps its timestep."""
    robot = robots["planar3"]
    env = ViaPointTask(robot, num_envs=1, horizon=4, frame_skip=2, timestep=0.004)
    assert env.dt == pytest.approx(0.008) and robot.mj_model.opt.timestep == pytest.approx(0.002)
    out = env.rollout(4, _zeros(env), break_when_any_done=False)
    assert out["next", "time"][0, :, 0].tolist() == pytest.approx([0.008, 0.016, 0.024, 0.032])
    with pytest.raises(ValueError, match="timestep must be > 0"):
        ViaPointTask(robot, timestep=0.0)


def test_episode_numbering(robots):
    """Slot s's r-th episode is r * total + s; a reset that follows no step keeps the number; set_seed restarts
    it; the numbering checkpoints through state_dict; the start state is a function of the episode key."""
    zero = lambda td: td.set("action", torch.zeros(td.batch_size[0], 3, dtype=torch.float64))  # noqa: E731
    make = lambda n: ViaPointTask(robots["planar3"], num_envs=n, horizon=2, init_noise=0.1, seed=5)  # noqa: E731
    env = make(2)
    first = env.rollout(2, zero, break_when_any_done=False)
    env.reset()  # a reset more before the rollout's own: no new number for an episode that never stepped
    second = env.rollout(2, zero, break_when_any_done=False)
    assert first["episode"][:, 0, 0].tolist() == [0, 1] and second["episode"][:, 0, 0].tolist() == [2, 3]
    assert (first["episode_key"][:, 0, 0] == episode_keys(5, torch.tensor([0, 1]))).all()
    wide = make(4).reset()  # episodes 0..3 in one env: the same start states
    torch.testing.assert_close(wide["q"], torch.cat([first["q"][:, 0], second["q"][:, 0]]), rtol=0, atol=0)
    placed = make(2)
    placed.assign_slots(2, 4, first_round=1)  # slots 2, 3 of 4, from round 1: episodes 6, 7
    assert placed.reset()["episode"][:, 0].tolist() == [6, 7]
    state = placed.state_dict()
    resumed = make(2)
    resumed.load_state_dict(state)
    assert resumed.reset()["episode"][:, 0].tolist() == [6, 7]
    env.set_seed(5)
    torch.testing.assert_close(env.reset()["q"], first["q"][:, 0], rtol=0, atol=0)
    with pytest.raises(ValueError, match="offset \\+ num_envs = 3 \\+ 2 must be <= total = 4"):
        placed.assign_slots(3, 4)
    with pytest.raises(ValueError, match="first_round must be an int >= 0"):
        placed.assign_slots(0, 4, first_round=-1)


def test_step_mdp_is_torchrls(robots):
    """The env's one-pass step_mdp gives TorchRL's next root: the same keys, the very tensors (no copies), nested root
    entries shallow-copied; a tensordict with named dimensions goes through TorchRL's own."""
    from tensordict import TensorDict
    from torchrl.envs.utils import _StepMDP

    env = make_env("tball", robot=robots["arm7"], num_envs=3, horizon=4, dynamics_observations=True, seed=0)
    reference = _StepMDP(env, exclude_action=False)
    td = env.reset().set("action", torch.zeros(3, 7, dtype=torch.float64))
    td.set(("collector", "traj_ids"), torch.arange(3))
    out = env.step(td)
    ours, theirs = env._step_mdp(out), reference(out)
    assert type(env._step_mdp).__name__ == "_FlatStepMDP"
    assert set(ours.keys(True, True)) == set(theirs.keys(True, True)) and "reward" not in ours.keys()
    for key in theirs.keys(True, True):
        assert ours.get(key) is theirs.get(key), key
    assert ours["collector"] is not out["collector"]  # a shallow copy, as TorchRL's
    named = TensorDict(out.to_dict(), batch_size=[3], names=["env"])
    assert env._step_mdp(named).names == reference(named).names == ["env"]
    del out["next", "ball_pos"]  # a "next" without a carried key: TorchRL's own, which keeps the root's entry
    ours, theirs = env._step_mdp(out), reference(out)
    assert set(ours.keys(True, True)) == set(theirs.keys(True, True)) and ours["ball_pos"] is theirs["ball_pos"]


def test_step_and_maybe_reset_is_torchrls(robots):
    """The env's step_and_maybe_reset (next set unvalidated) gives TorchRL's: the stepped tensordict and the next root,
    every key equal, through two horizons' resets; a partial-step mask goes through TorchRL's own."""
    from torchrl.envs import EnvBase

    make = lambda: make_env("tball", robot=robots["arm7"], num_envs=3, horizon=3, dynamics_observations=True,  # noqa: E731
                            seed=0)
    ours_env, their_env = make(), make()
    ours, theirs = ours_env.reset(), their_env.reset()
    torques = torch.tensor([0.0, 30.0, 0.0, 20.0, 0.0, 5.0, 0.0], dtype=torch.float64).expand(3, 7)
    for step in range(8):
        if step == 7:
            for td in (ours, theirs):
                td.set("_step", torch.ones(3, dtype=torch.bool))
        stepped, ours = ours_env.step_and_maybe_reset(ours.set("action", torques))
        reference, theirs = EnvBase._step_and_maybe_reset(their_env, theirs.set("action", torques))
        for a, b in ((stepped, reference), (ours, theirs)):
            assert set(a.keys(True, True)) == set(b.keys(True, True))
            for key in b.keys(True, True):
                assert torch.equal(a[key], b[key]), key
    assert ours_env.step_count.tolist() == [2, 2, 2]  # two resets, after steps 3 and 6


def test_arrays_become_tensors_of_the_env_dtype(robots):
    """_tensor: a float64 array of a CPU float64 env as it is (its memory shared), any other array or env converted."""
    env, env32 = (ViaPointTask(robots["planar3"], num_envs=2, dtype=dtype) for dtype in (torch.float64, torch.float32))
    array = np.arange(3.0)
    assert env._tensor(array).dtype == torch.float64 and np.shares_memory(env._tensor(array).numpy(), array)
    assert env._tensor(array.astype(np.float32)).dtype == env._tensor(np.arange(3)).dtype == torch.float64
    assert env32._tensor(array).dtype == torch.float32 and torch.equal(env32._tensor(array), torch.arange(3.0))


def test_episode_observations_change_only_at_a_reset(robots):
    """"episode", "episode_key" and "unstable" are made at a reset (or a divergence): an episode's steps share them,
    and a renumbering (assign_slots) shows at the next reset, where number and key change together."""
    env = ViaPointTask(robots["planar3"], num_envs=2, horizon=3, seed=5)
    zero = _zeros(env)
    td = env.reset()
    observed = [td]
    for _ in range(2):
        td = env.step(zero(td))
        observed.append(td["next"])
        td = env._step_mdp(td)
    for key in ("episode", "episode_key", "unstable"):
        assert all(obs[key] is observed[0][key] for obs in observed), key
    env.assign_slots(2, 4)  # slots 2, 3 of 4 from round 0: the running episodes keep their numbers and keys
    running = env.step(zero(td))["next"]
    assert running["episode"][:, 0].tolist() == [0, 1]
    assert torch.equal(running["episode_key"][:, 0], episode_keys(5, torch.tensor([0, 1])))
    fresh = env.reset()  # the row had stepped since the renumbering: its round 1, episodes 1 * 4 + 2, 1 * 4 + 3
    assert fresh["episode"][:, 0].tolist() == [6, 7]
    assert torch.equal(fresh["episode_key"][:, 0], episode_keys(5, torch.tensor([6, 7])))


class _Ragged(BatchedMujocoEnv):
    """Task hooks that return values the env's own TensorDict path does not trust: a nested dict, a bad batch size."""

    def _reward(self, obs, action):
        return torch.zeros(self.num_envs, dtype=self.dtype)

    def _task_observations(self):
        n = self.num_envs + self.bad
        return {"extra": {"flag": torch.ones(n, 1, dtype=torch.bool)}}


def test_task_observations_that_are_not_ready_are_validated(robots):
    env = _Ragged(robots["planar3"], num_envs=2, horizon=2)
    env.bad = 0
    out = env.rollout(2, _zeros(env), break_when_any_done=False)  # a nested dict: built by the validating constructor
    assert out["next", "extra", "flag"].all() and out["next", "extra", "flag"].shape == (2, 2, 1)
    env.bad = 1
    with pytest.raises(RuntimeError, match="batch"):  # a wrong batch size: TensorDict's own error, as before
        env.reset()


def test_tball_numpy_observations_are_the_torch_formulas(robots):
    """The T-ball observations and reward computed in numpy on MuJoCo's arrays have the bits of the torch formulas on
    the observed state; the bat-ball clearance is MuJoCo's own geom distance (mj_geomDistance)."""
    from mpskills.sim import landing_point

    env = make_env("tball", robot=robots["arm7"], num_envs=4, horizon=6, seed=0)
    rng = np.random.default_rng(0)
    pos, vel = rng.normal(size=(50, 3)), rng.normal(size=(50, 3)) * 4
    as_torch = landing_point(torch.from_numpy(pos), torch.from_numpy(vel), env.gravity, env.ball_radius)
    assert np.array_equal(landing_point(pos, vel, env.gravity, env.ball_radius), as_torch.numpy())
    td = env.reset()
    torques = torch.tensor([0.0, 30.0, 0.0, 20.0, 0.0, 5.0, 0.0], dtype=torch.float64).expand(4, 7)
    for _ in range(env.horizon):
        td = env.step(td.set("action", torques))
        obs = td["next"]
        landing = landing_point(obs["ball_pos"], obs["ball_vel"], env.gravity, env.ball_radius)
        flight = landing - torch.from_numpy(env._ball_start[:, :2])
        assert torch.equal(obs["landing"], landing)
        assert torch.equal(obs["distance"][:, 0], flight @ env.target_direction)
        effort = -env.c_u * (torques / torch.from_numpy(env._effort)).square().sum(-1) * env.dt
        if env.step_count[0] < env.horizon:
            assert torch.equal(obs["reward"][:, 0], effort)
        td = env._step_mdp(td)
    gap = env._bat_gap(env._qpos[:, env._ball_q:env._ball_q + 3])
    data = mujoco.MjData(env.model)
    for i in range(env.num_envs):
        data.qpos[:], data.qvel[:] = env._qpos[i], env._qvel[i]
        mujoco.mj_forward(env.model, data)
        assert gap[i] == pytest.approx(mujoco.mj_geomDistance(env.model, data, env._bat_geom, env._ball_geom, 10.0, None),
                                       abs=1e-9)
