"""Skills as artifacts: skill policies pickle and deep-copy, and a skill file replays bitwise in a new process.

The reference for every round trip is the original module itself: the same deterministic rollout (float64, CPU)
on the same seeded env, compared with ``torch.equal`` (bitwise, NaN-free).
"""

import copy
import pickle
import subprocess
import sys
import textwrap

import pytest
import torch
from pytorch_kinematics.transforms import matrix_to_quaternion, quaternion_to_matrix
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mpskills.control import (ComputedTorqueController, LearnedOSC, MujocoForwardDynamics, OperationalSpaceController,
                              PDGravityController)
from mpskills.policies import (CandidateSearch, DMPPolicy, GaussianSearch, Skill, TaskSpaceDMPPolicy, load_skill,
                               save_skill)
from mpskills.policies.skill_file import FORMAT, FORMAT_VERSION
from mpskills.primitives import DMP, PoseDMP, RhythmicDMP, finite_difference
from mpskills.sim import load_swing_demo, make_env

HORIZON, N_ENVS, SEED = 25, 2, 3
ENV_KWARGS = {"horizon": HORIZON, "dynamics_observations": True, "tee_noise": 0.02}


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _rollout(env, policy, explore=False):
    """Deterministic episodes of ``policy``, or exploring ones (drawn from the env's episode keys)."""
    with set_exploration_type(ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC):
        return env.rollout(env.horizon, policy, break_when_any_done=False)


def _skills(robot):
    """Three tball skills, like train/tball.py's: joint DMP + computed torque (episodic search), flange PoseDMP +
    pose OSC with the joint demonstration as null-space posture (per-step coupling noise), and the same through a
    LearnedOSC after one RWR fit."""
    demo = load_swing_demo()
    q, dt = demo["q"], demo["dt"]
    dmp = DMP.from_demonstration(q, dt, n_basis=8)
    generator = torch.Generator().manual_seed(0)
    search = GaussianSearch(dmp.get_parameters() + 0.3 * torch.randn(dmp.n_parameters, generator=generator,
                                                                       dtype=torch.float64), 0.05)
    ctc = ComputedTorqueController(robot, kp=300.0, kd=35.0)
    joint = DMPPolicy(dmp, ctc, 0.01, HORIZON, search=search, dynamics="sim")

    pos, rot = robot.forward_kinematics(q)
    pose = PoseDMP.from_demonstration(pos, matrix_to_quaternion(rot), dt, n_basis=8)
    pose.parameter_names = ("weights", "goal")
    qd = finite_difference(q, dt)
    posture = (q, qd, finite_difference(qd, dt))
    osc = OperationalSpaceController(robot, "inertia", "pose", kp=500.0, null_space="posture", q_rest=q[0],
                                     kp_null=30.0, kd_null=11.0, singular_threshold=0.1)
    task = TaskSpaceDMPPolicy(pose, osc, 0.01, HORIZON, coupling_std=0.5, dynamics="sim", posture=posture)

    learned = LearnedOSC.from_states(osc, q, 3, generator=generator, posture_input=True, overlap=3.0)
    k = torch.arange(0, q.shape[0], 4)
    kin = osc.kinematics(q[k], qd[k])
    reference = tuple(r[k] for r in pose.rollout(q.shape[0], dt))
    xdd = osc.desired_acceleration(kin, reference[0], torch.cat([reference[1], reference[4]], -1),
                                   torch.cat([reference[2], reference[5]], -1), quaternion_to_matrix(reference[3]))
    qdd0 = osc.null_space_acceleration(q[k], qd[k], tuple(p[k] for p in posture))
    learned.fit(learned.collect(q[k], qd[k], xdd, MujocoForwardDynamics(robot), 8, generator=generator, qdd0=qdd0))
    learned_policy = TaskSpaceDMPPolicy(pose, learned, 0.01, HORIZON, posture=posture)
    return {"joint": joint, "task": task, "learned": learned_policy}


@pytest.fixture(scope="module")
def skills(arm7):
    return _skills(arm7)


@pytest.fixture(scope="module")
def env(arm7):
    return make_env("tball", robot=arm7, num_envs=N_ENVS, seed=SEED, **ENV_KWARGS)


# ------------------------------------------------------------------------------------------- pickle / deepcopy
def _one_step(env, policy):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(env.reset())


@pytest.mark.parametrize("name", ["joint", "task", "learned"])
def test_pickle_and_deepcopy_give_the_same_step_and_an_independent_copy(skills, env, name):
    policy = skills[name]
    expected, state = _one_step(env, policy), copy.deepcopy(policy.state_dict())
    for clone in (pickle.loads(pickle.dumps(policy)), copy.deepcopy(policy)):
        out = _one_step(env, clone)
        for key in policy.out_keys:
            assert torch.equal(out[key], expected[key]), key
        assert _robot(clone) is not _robot(policy) and _robot(clone).description() == _robot(policy).description()
        with torch.no_grad():  # change everything the copy holds: the original keeps its own
            for tensor in [*clone.parameters(), *clone.buffers()]:
                if tensor.is_floating_point():
                    tensor.mul_(2.0).add_(1.0)
        if name != "joint":  # one robot for the controller and the executor, as in the original; scalar gains too
            assert _robot(clone) is clone.module.executor.robot
            _task(clone.controller).kp_null = 99.0
        assert _same_state(policy.state_dict(), state)
        for key in policy.out_keys:
            assert torch.equal(_one_step(env, policy)[key], expected[key]), key


def _same_state(a: dict, b: dict) -> bool:
    """Two state dicts with the same keys and bitwise equal tensors (equal extra states)."""
    return list(a) == list(b) and all(torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y
                                      for x, y in zip(a.values(), b.values()))


def _task(controller):
    return controller.task if isinstance(controller, LearnedOSC) else controller


def _robot(policy):
    return _task(policy.controller).robot


# ------------------------------------------------------------------------------------------- new process
_CHILD = textwrap.dedent("""
    import pickle, sys, torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from mpskills.policies import load_skill
    torch.set_num_threads(1)
    work = torch.load(sys.argv[1], weights_only=True)
    out = {}
    for name, path in work["files"].items():
        skill = load_skill(path)
        for explore in (False, True):
            env = skill.make_env(num_envs=work["n_envs"], seed=work["seed"])
            mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
            with set_exploration_type(mode):
                episodes = env.rollout(env.horizon, skill.policy, break_when_any_done=False)
            out[f"{name}/{explore}"] = {"action": episodes["action"], "q": episodes["next", "q"]}
    with open(work["pickled"], "rb") as file:
        policy, td = pickle.load(file)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out["pickled"] = policy(td)["action"]
    torch.save(out, sys.argv[2])
""")


@pytest.fixture(scope="module")
def fresh_process(skills, arm7, tmp_path_factory):
    """Each skill saved, then loaded and rolled out in a new interpreter (and a pickled policy stepped there)."""
    folder = tmp_path_factory.mktemp("skills")
    files = {name: str(policy.save(folder / f"{name}.pt", task="tball", env_kwargs=ENV_KWARGS,
                                   metadata={"name": name, "figures": [1.5, 2]}))
             for name, policy in skills.items()}
    env = make_env("tball", robot=arm7, num_envs=N_ENVS, seed=SEED, **ENV_KWARGS)
    td = env.reset()
    with open(folder / "pickled.pkl", "wb") as file:
        pickle.dump((skills["task"], td), file)
    torch.save({"files": files, "n_envs": N_ENVS, "seed": SEED, "pickled": str(folder / "pickled.pkl")},
               folder / "work.pt")
    result = subprocess.run([sys.executable, "-c", _CHILD, str(folder / "work.pt"), str(folder / "out.pt")],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return files, td, torch.load(folder / "out.pt", weights_only=True)


@pytest.mark.parametrize("name", ["joint", "task", "learned"])
def test_a_loaded_skill_replays_the_original_bitwise_in_a_new_process(skills, arm7, fresh_process, name):
    """Deterministic episodes, and exploring ones (the search distribution / coupling scale restored; the draws come
    from the env's episode keys)."""
    out = fresh_process[2]
    for explore in (False, True):
        env = make_env("tball", robot=arm7, num_envs=N_ENVS, seed=SEED, **ENV_KWARGS)
        episodes = _rollout(env, skills[name], explore)
        assert torch.isfinite(episodes["action"]).all()
        assert torch.equal(out[f"{name}/{explore}"]["action"], episodes["action"])
        assert torch.equal(out[f"{name}/{explore}"]["q"], episodes["next", "q"])
    if name != "learned":  # the exploring replay is no deterministic one
        assert not torch.equal(out[f"{name}/True"]["action"], out[f"{name}/False"]["action"])


def test_a_pickled_policy_steps_in_a_new_process(skills, fresh_process):
    _, td, out = fresh_process
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(out["pickled"], skills["task"](td.clone())["action"])


# ------------------------------------------------------------------------------------------- the file
def _plain_types(value) -> bool:
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain_types(v) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return all(_plain_types(v) for v in value)
    return value is None or isinstance(value, (bool, int, float, str, torch.Tensor, torch.dtype))


def test_the_file_is_a_plain_dict_that_loads_with_weights_only(skills, fresh_process):
    files = fresh_process[0]
    raw = torch.load(files["learned"], weights_only=True)
    assert (raw["format"], raw["format_version"]) == (FORMAT, FORMAT_VERSION) == ("mpskills-skill", 1)
    assert _plain_types(raw)
    assert raw["policy"]["class"] == "TaskSpaceDMPPolicy" and raw["policy"]["dynamics"] == "robot"
    assert raw["primitive"]["class"] == "PoseDMP" and raw["primitive"]["parameter_names"] == ["weights", "goal"]
    assert raw["controller"]["class"] == "LearnedOSC"
    assert raw["controller"]["settings"]["task"]["class"] == "OperationalSpaceController"
    state = raw["controller"]["state_dict"]
    assert state["task._extra_state"] == {"kp_null": 30.0, "kd_null": 11.0, "singular_threshold": 0.1}
    assert torch.equal(state["theta"], skills["learned"].controller.theta)
    assert torch.equal(state["task.kp"], torch.full((6,), 500.0, dtype=torch.float64))
    assert raw["robot"] == {"urdf": "arm7", "ee_link": "ee_link", "kinematics": "native"}
    assert raw["env_kwargs"] == {"robot": "arm7", **ENV_KWARGS} and raw["task"] == "tball"
    assert raw["metadata"] == {"name": "learned", "figures": [1.5, 2]}
    joint = torch.load(files["joint"], weights_only=True)
    assert joint["controller"]["class"] == "ComputedTorqueController" and joint["policy"]["dynamics"] == "sim"
    assert torch.equal(joint["search"]["state_dict"]["mean"], skills["joint"].search.mean.detach())
    assert joint["policy"]["coupling_std"] is None and joint["policy"]["posture"] is None
    task = torch.load(files["task"], weights_only=True)
    assert torch.equal(task["policy"]["coupling_std"], torch.full((6,), 0.5, dtype=torch.float64))
    assert task["policy"]["posture"].shape == (3, load_swing_demo()["q"].shape[0], 7) and task["search"] is None


def test_load_skill_rebuilds_the_skill_and_its_env(skills, fresh_process, arm7):
    files = fresh_process[0]
    skill = load_skill(files["task"])
    assert isinstance(skill, Skill) and skill.format_version == 1 and skill.task == "tball"
    assert skill.env_kwargs == {"robot": "arm7", **ENV_KWARGS} and skill.metadata["name"] == "task"
    policy = skill.policy
    assert isinstance(policy, TaskSpaceDMPPolicy) and policy.search is None
    assert policy.controller.get_extra_state() == skills["task"].controller.get_extra_state()
    assert _same_state(policy.state_dict(), skills["task"].state_dict())
    assert policy.controller.robot is policy.module.executor.robot and policy.controller.robot.description() == \
        arm7.description()
    env = skill.make_env(num_envs=3, seed=5)
    assert (env.num_envs, env.horizon, env.dynamics_observations, env.tee_noise) == (3, HORIZON, True, 0.02)
    assert env.robot is policy.controller.robot
    reference = make_env("tball", robot=arm7, num_envs=3, seed=5, **ENV_KWARGS)
    assert torch.equal(env.reset()["ball_pos"], reference.reset()["ball_pos"])
    assert skill.make_env(horizon=7, tee_noise=0.0).horizon == 7  # overrides replace stored arguments
    assert DMPPolicy.load(files["joint"]).search is not None
    with pytest.raises(ValueError, match="holds a TaskSpaceDMPPolicy, not a DMPPolicy"):
        DMPPolicy.load(files["task"])
    assert isinstance(TaskSpaceDMPPolicy.load(files["learned"]).controller, LearnedOSC)


def test_map_location_and_dtype_follow_the_stored_tensors(tmp_path, planar3):
    dmp = DMP(3, 4, goal=torch.ones(3), dtype=torch.float32)
    policy = DMPPolicy(dmp, ComputedTorqueController(planar3).to(torch.float32), 0.01, 5, coupling_std=0.1)
    path = policy.save(tmp_path / "skill.pt")
    loaded = load_skill(path, map_location="cpu")
    assert loaded.policy.primitive.weights.dtype == torch.float32 and loaded.policy.controller.kp.dtype == torch.float32
    assert loaded.task is None and loaded.env_kwargs == {} and loaded.metadata == {}
    with pytest.raises(ValueError, match="saved without a task"):
        loaded.make_env()


def test_a_float32_skill_replays_the_original_bitwise(tmp_path, planar3):
    """A float32 skill (imitated DMP, search, computed torque made float32 with .to) acts as the original after
    load: the controller's joint damping, a buffer left out of its state, is float32 again (was float64: actions
    off by ~1e-8)."""
    s = torch.linspace(0, 1, 30)[:, None]
    dmp = DMP.from_demonstration(torch.tensor([0.3, -0.4, 0.5]) * (10 * s**3 - 15 * s**4 + 6 * s**5), 0.01, 6)
    controller = ComputedTorqueController(planar3).to(torch.float32)
    policy = DMPPolicy(dmp, controller, 0.01, 20, search=GaussianSearch(dmp.get_parameters(), 0.05))
    skill = load_skill(policy.save(tmp_path / "f32.pt", task="via_point", env_kwargs={"horizon": 20}))
    assert skill.policy.controller.damping.dtype == torch.float32
    expected = _rollout(make_env("via_point", robot=planar3, num_envs=2, seed=4, horizon=20), policy, explore=True)
    episodes = _rollout(skill.make_env(num_envs=2, seed=4), skill.policy, explore=True)
    assert torch.isfinite(expected["action"]).all()
    for key in ("action", "theta"):
        assert torch.equal(episodes[key], expected[key]), key


def _variants(planar3, arm7):
    """Skills beside the T-ball's: a rhythmic DMP through PD + gravity with a learnable full-covariance search; an
    ask/tell learner's candidates; a position DMP through the identity-metric OSC without null space."""
    g = torch.Generator().manual_seed(1)
    rhythmic = RhythmicDMP(3, 6, weights=torch.randn(3, 6, generator=g, dtype=torch.float64), goal=torch.full((3,), 0.3),
                           r0=1.5, r_start=0.5, alpha_r=4.0, tau=0.2, dtype=torch.float64)
    full = GaussianSearch(rhythmic.get_parameters(), torch.linspace(0.1, 0.3, 18), covariance="full", learn_std=True)
    with torch.no_grad():
        full.scale_offdiag.normal_(0.0, 0.01, generator=g)
    yield "via_point", planar3, DMPPolicy(rhythmic, PDGravityController(planar3, [60.0, 50.0, 40.0], 6.0), 0.01, 20,
                                          search=full)
    dmp = DMP(3, 5, goal=torch.tensor([0.2, -0.1, 0.3]), dtype=torch.float64)
    dmp.parameter_names = ("goal", "weights")
    candidates = CandidateSearch(GaussianSearch(dmp.get_parameters(), 0.2), batch_size=2)
    candidates.set(dmp.get_parameters() + torch.randn(2, dmp.n_parameters, generator=g, dtype=torch.float64))
    yield "via_point", planar3, DMPPolicy(dmp, ComputedTorqueController(planar3), 0.01, 20, search=candidates,
                                          start_from_state=False, dynamics="sim")
    position = DMP(3, 5, y0=torch.tensor([0.3, 0.0, 0.6]), goal=torch.tensor([0.35, 0.05, 0.55]), dtype=torch.float64)
    osc = OperationalSpaceController(arm7, "identity", "position", kp=[300.0, 200.0, 100.0], kd=20.0,
                                     clip_torques=False, singular_threshold=0.01)
    yield "via_point", arm7, TaskSpaceDMPPolicy(position, osc, 0.01, 20, coupling_std=[0.1, 0.2, 0.3])


def test_other_primitives_searches_and_controllers_round_trip(tmp_path, planar3, arm7):
    """Exploring episodes (drawn from the env's episode keys) equal the original's bitwise after save and load."""
    for i, (task, robot, policy) in enumerate(_variants(planar3, arm7)):
        path = policy.save(tmp_path / f"{i}.pt", task=task, env_kwargs={"horizon": 20, "dynamics_observations": True})
        skill = load_skill(path)
        assert type(skill.policy.search) is type(policy.search) and type(skill.policy.primitive) is type(policy.primitive)
        assert _same_state(skill.policy.state_dict(), policy.state_dict())
        assert skill.policy.primitive.parameter_names == policy.primitive.parameter_names
        expected = _rollout(make_env(task, robot=robot, num_envs=2, seed=4, horizon=20, dynamics_observations=True),
                            policy, explore=True)
        episodes = _rollout(skill.make_env(num_envs=2, seed=4), skill.policy, explore=True)
        assert torch.isfinite(expected["action"]).all()
        for key in ("action", "theta"):
            assert torch.equal(episodes[key], expected[key]), (i, key)


# ------------------------------------------------------------------------------------------- errors
def test_loading_errors_name_the_file_and_what_was_expected(tmp_path, fresh_process):
    files = fresh_process[0]
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_skill(tmp_path / "missing.pt")
    text = tmp_path / "text.pt"
    text.write_text("not a skill")
    with pytest.raises(ValueError, match="text.pt.*cannot be read as an mpskills-skill file"):
        load_skill(text)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="other.pt.*format='mpskills-skill'"):
        load_skill(other)
    code = tmp_path / "code.pt"
    torch.save(torch.nn.Linear(2, 2), code)  # a pickled module: weights_only refuses it, nothing runs
    with pytest.raises(ValueError, match="code.pt.*weights_only=True"):
        load_skill(code)
    raw = torch.load(files["joint"], weights_only=True)
    for label, change, message in (
            ("newer", lambda r: r.update(format_version=2), "format version 2.*reads versions 1 to 1"),
            ("controller", lambda r: r["controller"].update({"class": "os.system"}), "unknown class 'os.system'"),
            ("primitive", lambda r: r["primitive"].update({"class": "CartesianDMP"}), "unknown class 'CartesianDMP'"),
            ("policy", lambda r: r["policy"].pop("horizon"), "lacks the entry 'horizon'")):
        changed = copy.deepcopy(raw)
        change(changed)
        torch.save(changed, tmp_path / f"{label}.pt")
        with pytest.raises(ValueError, match=f"{label}.pt.*{message}"):
            load_skill(tmp_path / f"{label}.pt")


def test_saving_errors_name_the_argument(tmp_path, skills, planar3):
    policy = skills["joint"]
    with pytest.raises(ValueError, match="metadata.*'bad'.*got object"):
        policy.save(tmp_path / "a.pt", metadata={"bad": object()})
    with pytest.raises(ValueError, match="env_kwargs: given without a task"):
        policy.save(tmp_path / "a.pt", env_kwargs={"horizon": 5})
    with pytest.raises(ValueError, match="task: expected one of"):
        policy.save(tmp_path / "a.pt", task="juggling")
    with pytest.raises(ValueError, match=r"\['num_envs'\] are chosen when the env is made"):
        policy.save(tmp_path / "a.pt", task="tball", env_kwargs={"num_envs": 4, "dynamics_observations": True})
    with pytest.raises(ValueError, match="env_kwargs\\['robot'\\]: expected the policy's robot"):
        policy.save(tmp_path / "a.pt", task="tball", env_kwargs={"robot": "planar3", "dynamics_observations": True})
    with pytest.raises(ValueError, match="dynamics='sim'.*needs dynamics_observations=True"):
        policy.save(tmp_path / "a.pt", task="tball", env_kwargs={"horizon": 5})
    with pytest.raises(ValueError, match="policy: expected one of"):
        save_skill(tmp_path / "a.pt", policy.controller)
    osc = OperationalSpaceController(planar3, lambda q: torch.eye(3, dtype=q.dtype).expand(*q.shape[:-1], 3, 3),
                                     "position")
    with pytest.raises(ValueError, match="callable metric cannot be saved"):
        TaskSpaceDMPPolicy(DMP(3, 4, dtype=torch.float64), osc, 0.01, 5).save(tmp_path / "a.pt")
    assert not any(tmp_path.iterdir())  # nothing written, not even a temporary file
    env_kwargs = {"robot": policy.controller.robot, "dynamics_observations": True}
    path = policy.save(tmp_path / "a.pt", task="tball", env_kwargs=env_kwargs)
    assert load_skill(path).env_kwargs == {"robot": "arm7", "dynamics_observations": True}
