"""make_collector: every backend and split yields the episodes env.rollout runs, batch after batch.

The reference is one plain env with the same seed, rolled out ``B / num_envs`` times per batch: its
rollouts run the global episodes ``t B .. t B + B - 1``, which is what batch ``t`` of every collector must
hold, row by row. Between batches the policy changes the way a learner's update does (the search mean
moves; an ask/tell learner's candidates are replaced), so the second batch also checks that the weights --
parameters and buffers -- reached the workers.

Equality: the random draws (theta, the start states, episode numbers and keys) bitwise on every backend
and split; the rest (the dynamics) bitwise in one process with the same ``num_envs``, else to
``DYNAMICS_TOL``: the DMP's reference rollout is one MKL GEMM over ``batch * n_dofs`` columns
(``DMP._rollout_basis``) whose rounding depends on how many episodes start together and on the number of
threads (TorchRL's workers run with fewer): 2e-16 in ``q_ref``, 1e-10 N m in the torques after the PD
gains, 3e-13 rad in ``q`` over the 6 steps.
"""

import functools
import multiprocessing
import os
import subprocess
import sys

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mpskills.collect import make_collector
from mpskills.control import PDGravityController
from mpskills.policies import CandidateSearch, DMPPolicy, GaussianSearch
from mpskills.primitives import DMP
from mpskills.sim import make_env

HORIZON, B, SEED = 6, 4, 7
DYNAMICS_TOL = 1e-9
# via point: GaussianSearch (keyed exploration, a learner moving the mean); T-ball: CandidateSearch (an
# ask/tell learner's candidates) and the tee's keyed start perturbation
TASKS = {"via_point": dict(task="via_point", robot="planar3", init_noise=0.05),
         "tball": dict(task="tball", robot="arm7", init_noise=0.02, tee_noise=0.02)}


def _env_fn(name, num_envs, **kwargs):
    return functools.partial(make_env, num_envs=num_envs, horizon=HORIZON, dynamics_observations=True,
                             **TASKS[name], **kwargs)


def _policy(name):
    env = _env_fn(name, 1)()
    dmp = DMP(env.n_dofs, 3, goal=env.q0 + 0.2, y0=env.q0, tau=HORIZON * env.dt, dtype=torch.float64)
    controller = PDGravityController(env.robot, 50.0, 5.0)
    search = GaussianSearch(torch.zeros(dmp.n_parameters, dtype=torch.float64), 5.0)
    if name == "tball":
        search = CandidateSearch(search, B)
    return DMPPolicy(dmp, controller, env.dt, HORIZON, search=search, dynamics="sim")


def _prepare(policy, t):
    """The policy of batch ``t``: the mean after ``t`` updates, or the candidates the learner asks for."""
    with torch.no_grad():
        if isinstance(policy.search, CandidateSearch):
            P = policy.search.n_params
            policy.search.set(5.0 * torch.arange(t * B * P, (t + 1) * B * P, dtype=torch.float64).reshape(B, P).sin())
        else:
            policy.search.mean.fill_(10.0 * t)


@functools.cache
def _reference(name, num_envs=B):
    """Batches ``t = 0, 1``: ``B / num_envs`` calls of ``env.rollout`` on one env (episodes ``t B .. t B + B - 1``)."""
    env, policy = _env_fn(name, num_envs, seed=SEED)(), _policy(name)
    batches = []
    for t in range(2):
        _prepare(policy, t)
        with torch.no_grad():
            rollouts = [env.rollout(HORIZON, policy, break_when_any_done=False) for _ in range(B // num_envs)]
        batches.append(torch.cat(rollouts))
    return batches


def _collect(name, backend, num_envs, *, batches=2, prepare_from=0, env_kwargs=None, reset=False, warm_up=False,
             **kwargs):
    policy = _policy(name)
    _prepare(policy, prepare_from)
    if warm_up:  # a deterministic rollout on num_envs envs first, as a training script evaluates before it collects
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            _env_fn(name, num_envs)().rollout(HORIZON, policy, break_when_any_done=False)
    kwargs.setdefault("seed", SEED)
    collector = make_collector(_env_fn(name, num_envs, **(env_kwargs or {})), policy, B, backend=backend,
                               total_batches=batches, **kwargs)
    if reset:
        collector.reset()
    out = []
    try:
        for t, batch in enumerate(collector):
            out.append(batch.clone())  # the collector may reuse its buffers
            _prepare(policy, prepare_from + t + 1)  # a learner's update between batches
    finally:
        collector.shutdown()
    assert len(out) == batches
    return out


_DRAWN = ("theta", "episode", "episode_key")  # the random draws: bitwise equal whatever the split


def _assert_same_episodes(batches, reference, tolerance=0.0, first_batch=0):
    """Every entry of the reference rollout (observations incl. the task's, actions, rewards, theta, flags)
    equal (bitwise; the dynamics to ``tolerance`` absolute and relative), and the episode numbers the expected ones."""
    for batch, rollout in zip(batches, reference, strict=True):
        assert batch.shape == rollout.shape == (B, HORIZON)
        for key in rollout.keys(True, True):
            tol = 0.0 if key in _DRAWN or not rollout[key].is_floating_point() else tolerance
            torch.testing.assert_close(batch[key], rollout[key], rtol=tol, atol=tol, msg=lambda m, key=key: f"{key}: {m}")
        for key in ("q", "qd", *(["ball_pos"] if "ball_pos" in rollout.keys() else [])):
            torch.testing.assert_close(batch[key][:, 0], rollout[key][:, 0], rtol=0, atol=0)  # the keyed start state
    for t, batch in enumerate(batches, first_batch):
        assert batch["episode"][:, :, 0].tolist() == [[t * B + i] * HORIZON for i in range(B)]


@pytest.mark.parametrize("name", sorted(TASKS))
def test_reference_episodes_explore(name):
    """The reference itself: one theta per episode, distinct episodes, the policy's update seen in batch 2."""
    first, second = _reference(name)
    for rollout in (first, second):
        assert (rollout["theta"] == rollout["theta"][:, :1]).all()
        assert rollout["theta"][:, 0].unique(dim=0).shape[0] == B and rollout["q"][:, 0].unique(dim=0).shape[0] == B
        assert rollout["next", "truncated"][:, -1].all() and not rollout["next", "done"][:, :-1].any()
    if name == "tball":
        policy = _policy(name)
        _prepare(policy, 1)
        torch.testing.assert_close(second["theta"][:, 0], policy.search.candidates, rtol=0, atol=0)
        assert first["ball_pos"][:, 0].unique(dim=0).shape[0] == B  # the tee moves with the episode key
    else:
        assert (first["theta"].mean() - 0).abs() < 5 and (second["theta"].mean() - 10).abs() < 5


@pytest.mark.parametrize("name", sorted(TASKS))
@pytest.mark.parametrize("num_envs", [1, 2])
def test_local_matches_rollout(name, num_envs):
    """One process, the B episodes as B / num_envs rounds of num_envs envs; ``collector.reset()`` first (it zeroed
    ViaPointTask's targets in place when they were views of the env's own tensors)."""
    _assert_same_episodes(_collect(name, "local", num_envs, reset=True), _reference(name, num_envs))


@pytest.mark.parametrize("name", sorted(TASKS))
@pytest.mark.parametrize("num_envs", [1, 2])
def test_split_changes_only_rounding(name, num_envs):
    """The same episodes on B / num_envs rollouts of num_envs envs as on one rollout of B: the draws bitwise."""
    _assert_same_episodes(_reference(name, num_envs), _reference(name), tolerance=DYNAMICS_TOL)


def test_seed_from_env_fn_and_first_batch():
    """``seed=None`` keeps the seed env_fn gives; ``first_batch=1`` starts at episodes B .. 2B-1 (a resumed run)."""
    batches = _collect("via_point", "local", 2, batches=1, prepare_from=1, first_batch=1, seed=None,
                       env_kwargs={"seed": SEED})
    _assert_same_episodes(batches, _reference("via_point", 2)[1:], first_batch=1)


@pytest.fixture(scope="module")
def forkserver():
    """Workers forked from a server that imported mpskills once (seconds instead of tens of seconds to start)."""
    previous = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method("forkserver", force=True)
    multiprocessing.set_forkserver_preload(["mpskills.collect", "mpskills.sim", "mpskills.policies", "mpskills.control"])
    yield
    multiprocessing.set_start_method(previous, force=True)


@pytest.mark.parametrize(("name", "num_envs"), [("via_point", 2), ("tball", 1)])
def test_multiprocess_matches_rollout(forkserver, name, num_envs):
    """Two worker processes: slots 0..N-1 and N..2N-1 of 2N."""
    _assert_same_episodes(_collect(name, "multiprocess", num_envs, num_workers=2), _reference(name, num_envs),
                          tolerance=DYNAMICS_TOL)


def test_multiprocess_workers_write_their_own_episode_buffers(forkserver):
    """A policy whose last rollout had as many rows as each worker has envs arrives at the workers with its episode
    buffers of that size, in shared memory: each worker must still run its own episodes (they wrote the new episodes'
    references into the shared buffer in place, so both ran the one written last: h-C's audit, equal returns
    -25.59 / -25.59 where the episodes give -25.59 / -28.35)."""
    _assert_same_episodes(_collect("via_point", "multiprocess", 1, num_workers=2, warm_up=True),
                          _reference("via_point", 1), tolerance=DYNAMICS_TOL)


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray", reason="ray is in the 'distributed' extra")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.mark.parametrize(("name", "num_envs"), [("via_point", 1), ("tball", 2)])
def test_ray_matches_rollout(ray_session, name, num_envs):
    _assert_same_episodes(_collect(name, "ray", num_envs, num_workers=2), _reference(name, num_envs),
                          tolerance=DYNAMICS_TOL)


def test_endless_ray_collector_yields_batches(ray_session):
    """``total_batches=None`` is endless on Ray too (RayCollector collects only while frames < total_frames)."""
    policy = _policy("via_point")
    _prepare(policy, 0)
    collector = make_collector(_env_fn("via_point", 1), policy, B, backend="ray", num_workers=2, seed=SEED)
    try:
        batch = next(iter(collector)).clone()
    finally:
        collector.shutdown()
    _assert_same_episodes([batch], _reference("via_point", 1)[:1], tolerance=DYNAMICS_TOL)


def test_ray_workers_beyond_the_clusters_cpus_are_refused():
    """Each remote collector takes one CPU: more workers than the cluster's CPUs would wait forever (h-C's audit:
    --backend ray --workers 3 on this 2-CPU machine hung without a word). Refused before Ray starts anything."""
    import ray

    policy, env_fn = _policy("via_point"), _env_fn("via_point", 1)
    workers = 4 * (os.cpu_count() or 1) + 8
    with pytest.raises(ValueError, match=f"num_workers: {workers} one-CPU remote collectors need {workers} CPUs"):
        make_collector(env_fn, policy, workers, "ray", num_workers=workers)
    if not ray.is_initialized():  # a new local cluster of ray_init_config's CPUs
        with pytest.raises(ValueError, match="need 2 CPUs, a new local Ray cluster .ray_init_config num_cpus. has 1"):
            make_collector(env_fn, policy, 2, "ray", num_workers=2, ray_init_config={"num_cpus": 1})
        assert not ray.is_initialized()


def test_deterministic_collection_runs_the_mean():
    policy = _policy("via_point")
    collector = make_collector(_env_fn("via_point", 2), policy, 2, total_batches=1,
                               exploration_type=ExplorationType.DETERMINISTIC)
    batch = next(iter(collector))
    collector.shutdown()
    assert (batch["theta"] == policy.search.mean.detach()).all()


def test_fork_is_refused():
    """In a subprocess with a timeout, so that a hang could not block the suite."""
    code = ("import multiprocessing\n"
            "from mpskills.collect import make_collector\n"
            "multiprocessing.set_start_method('fork', force=True)\n"
            "try:\n"
            "    make_collector(None, None, 4, backend='multiprocess')  # refused before anything is built\n"
            "except ValueError as error:\n"
            "    print(error)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "'fork' start method can deadlock" in result.stdout and "set_start_method('spawn'" in result.stdout


def test_collector_errors():
    policy = _policy("via_point")
    env_fn = _env_fn("via_point", 2)
    with pytest.raises(ValueError, match="backend must be one of"):
        make_collector(env_fn, policy, 4, backend="mpi")
    with pytest.raises(ValueError, match="multiple of workers \\* num_envs = 2 \\* 2"):
        make_collector(env_fn, policy, 6, backend="multiprocess")
    with pytest.raises(ValueError, match="total_batches"):
        make_collector(env_fn, policy, 4, total_batches=0)
    with pytest.raises(ValueError, match="first_batch must be an int >= 0"):
        make_collector(env_fn, policy, 4, first_batch=-1)
    with pytest.raises(ValueError, match="num_workers must be a positive int"):
        make_collector(env_fn, policy, 4, backend="ray", num_workers=0)


def test_episode_batch_orders_episodes_by_number():
    """Frames [envs, k T] -> episodes [B, T] sorted by number: already sorted frames come back as they are, in
    the same order as the sorting path."""
    from tensordict import TensorDict

    from mpskills.collect import EpisodeBatch

    def frames(numbers):  # 2 envs, 2 episodes each of T = 3 steps
        episode = torch.tensor(numbers).reshape(2, 2, 1, 1).expand(2, 2, 3, 1).reshape(2, 6, 1)
        return TensorDict({"episode": episode, "x": episode.double() * 10}, batch_size=[2, 6])

    ordered, shuffled = EpisodeBatch(3)(frames([0, 1, 2, 3])), EpisodeBatch(3)(frames([0, 2, 1, 3]))
    for batch in (ordered, shuffled):
        assert batch["episode"][:, 0, 0].tolist() == [0, 1, 2, 3] and batch.batch_size == (4, 3)
        assert (batch["x"][:, :, 0] == 10 * batch["episode"][:, :, 0]).all()


def test_an_episode_that_ends_before_the_horizon_is_refused():
    """A task with a terminal condition (the env's ``_terminated`` hook) resets a row mid-batch: each [T] row of the
    batch then held the end of one episode and the start of the next (rows [0, 0, 0, 2, 2, 2] as env.rollout shows),
    handed to a learner as one episode."""
    from mpskills.sim import ViaPointTask

    class Early(ViaPointTask):
        def _terminated(self, obs):
            return obs["time"][:, 0] >= 2.5 * self.dt

    env_fn = functools.partial(Early, make_env("via_point", robot="planar3").robot, num_envs=2, horizon=HORIZON,
                               dynamics_observations=True)
    policy = _policy("via_point")
    rows = env_fn().rollout(HORIZON, policy, break_when_any_done=False)["episode"][:, :, 0]
    assert rows.tolist() == [[0, 0, 0, 2, 2, 2], [1, 1, 1, 3, 3, 3]]
    collector = make_collector(env_fn, policy, 4, seed=SEED, total_batches=1)
    try:
        with pytest.raises(ValueError, match=r"a row of 6 steps holds the episodes \[0, 2\]: an episode ended"):
            next(iter(collector))
    finally:
        collector.shutdown()


@pytest.mark.parametrize("name", sorted(TASKS))
def test_episode_collector_is_torchrl_collector(name):
    """EpisodeCollector's lean rollout yields TorchRL Collector's batches bitwise, every key incl. the trajectory
    ids (two episodes per env and batch: ids renewed mid-batch), and leaves the same carrier for the next batch."""
    from torchrl.collectors import Collector

    from mpskills.collect import EpisodeBatch, EpisodeCollector

    batches = {}
    for cls in (Collector, EpisodeCollector):
        policy = _policy(name)
        _prepare(policy, 0)
        collector = cls(_env_fn(name, 2, seed=SEED), policy, frames_per_batch=B * HORIZON, total_frames=2 * B * HORIZON,
                        reset_at_each_iter=False, use_buffers=True, device="cpu", postproc=EpisodeBatch(HORIZON),
                        auto_register_policy_transforms=False)
        if cls is EpisodeCollector:
            assert collector._lean()  # the lean loop runs, not the fallback to Collector.rollout
            # one line (Ray prefixes a remote worker's log lines with its repr's first line and prints the rest)
            assert repr(collector) == (f"EpisodeCollector(env={type(collector.env).__name__}[2], policy=DMPPolicy, "
                                       f"frames_per_batch={B * HORIZON // 2})")
        batches[cls] = [batch.clone() for batch in collector]
        batches[cls, "carrier"] = collector._carrier.clone()
        collector.shutdown()
    for ours, theirs in zip(batches[EpisodeCollector], batches[Collector], strict=True):
        assert set(ours.keys(True, True)) == set(theirs.keys(True, True))
        for key in theirs.keys(True, True):
            assert torch.equal(ours[key], theirs[key]), key
    assert batches[EpisodeCollector][1]["collector", "traj_ids"][:, 0].tolist() == [4, 5, 6, 7]
    for key in batches[Collector, "carrier"].keys(True, True):
        assert torch.equal(batches[EpisodeCollector, "carrier"][key], batches[Collector, "carrier"][key]), key


def test_episode_collector_falls_back_to_torchrl_rollout():
    """Settings outside the lean loop (here: no trajectory ids) run Collector.rollout itself."""
    from mpskills.collect import EpisodeCollector

    policy = _policy("via_point")
    _prepare(policy, 0)
    collector = EpisodeCollector(_env_fn("via_point", 2, seed=SEED), policy, frames_per_batch=B * HORIZON,
                                 total_frames=B * HORIZON, use_buffers=True, device="cpu", track_traj_ids=False,
                                 auto_register_policy_transforms=False)
    assert not collector._lean()
    batch = next(iter(collector))
    collector.shutdown()
    assert "collector" not in batch.keys() and batch.batch_size == (2, 2 * HORIZON)
    # the cached reference may have run under another torch thread count (earlier tests set it, TorchRL's process
    # shutdown raises it), which changes the DMP rollout's GEMM rounding: the dynamics to DYNAMICS_TOL, draws bitwise
    _assert_same_episodes([batch.reshape(B, HORIZON)[batch["episode"].reshape(B, HORIZON)[:, 0].argsort()]],
                          _reference("via_point", 2)[:1], tolerance=DYNAMICS_TOL)


def test_trajectory_ids_number_as_torchrl_does():
    """trajectory_ids against TorchRL's step-by-step rule (Collector._update_traj_ids: after a step, the envs whose
    trajectory ended get the pool's next ids in env order), on random end flags of a [3, 2] batch of envs."""
    from torchrl.collectors.utils import _TrajectoryPool

    from mpskills.collect import trajectory_ids

    T = 9
    ends = torch.rand(3, 2, T, generator=torch.Generator().manual_seed(0)) < 0.3
    ours_pool, their_pool = _TrajectoryPool(), _TrajectoryPool()
    first = ours_pool.get_traj_and_increment(6).view(3, 2)
    their_pool.get_traj_and_increment(6)
    ids, last = trajectory_ids(first, ends, ours_pool)
    running, expected = first.clone(), []
    for t in range(T):
        expected.append(running.clone())
        if ends[..., t].any():
            running = running.masked_scatter(ends[..., t], their_pool.get_traj_and_increment(int(ends[..., t].sum())))
    assert torch.equal(ids, torch.stack(expected, -1)) and torch.equal(last, running)
    assert ours_pool.get_traj_and_increment(1).item() == their_pool.get_traj_and_increment(1).item()
    none = trajectory_ids(first, torch.zeros_like(ends), ours_pool)  # no trajectory ends: the ids run on
    assert torch.equal(none[0], first.unsqueeze(-1).expand(3, 2, T)) and torch.equal(none[1], first)
