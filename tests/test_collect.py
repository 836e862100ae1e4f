"""make_collector: complete [B, T] episodes from each backend, and policy weights reaching the workers."""

import functools
import multiprocessing

import pytest
import torch
from torchrl.envs.utils import ExplorationType

from mpskills.collect import make_collector
from mpskills.control import PDGravityController
from mpskills.policies import DMPPolicy, GaussianSearch
from mpskills.primitives import DMP
from mpskills.sim import make_env

HORIZON = 6
ENV_FN = functools.partial(make_env, "via_point", robot="planar3", num_envs=2, horizon=HORIZON,
                           init_noise=0.05, dynamics_observations=True)


def _policy():
    env = ENV_FN()
    dmp = DMP(env.n_dofs, 3, goal=env.q0 + 0.2, y0=env.q0, tau=HORIZON * env.dt, dtype=torch.float64)
    controller = PDGravityController(env.robot, 50.0, 5.0)
    mean = torch.zeros(env.n_dofs * 3, dtype=torch.float64)
    return DMPPolicy(dmp, controller, env.dt, HORIZON, search=GaussianSearch(mean, 1e-3), dynamics="sim")


def _check_episodes(batch, n_episodes):
    assert batch.shape == (n_episodes, HORIZON)
    assert (batch["time"][:, 0] == 0).all()  # every row starts an episode ...
    assert batch["next", "truncated"][:, -1].all() and not batch["next", "done"][:, :-1].any()  # ... and ends it
    assert (batch["theta"] == batch["theta"][:, :1]).all()  # one draw per episode


def _collect_two_batches(backend, **kwargs):
    """Two batches; between them the search mean moves by +100, which the second batch's theta must show."""
    policy = _policy()
    collector = make_collector(ENV_FN, policy, 4, backend=backend, total_batches=2, seed=0, **kwargs)
    try:
        batches = []
        for batch in collector:
            batches.append(batch)
            with torch.no_grad():
                policy.search.mean.add_(100.0)  # a learner's update
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        _check_episodes(batch, 4)
    assert batches[0]["theta"].abs().max() < 1.0
    assert (batches[1]["theta"] - 100.0).abs().max() < 1.0
    return batches


def test_local_collector():
    torch.manual_seed(0)  # the policy draws from the global generator here, as in worker processes
    first, _ = _collect_two_batches("local")
    torch.manual_seed(0)
    again = _collect_two_batches("local")[0]
    torch.testing.assert_close(again["next", "q"], first["next", "q"], rtol=0, atol=0)  # seeded runs repeat
    policy = _policy()
    evaluation = make_collector(ENV_FN, policy, 2, total_batches=1, exploration_type=ExplorationType.DETERMINISTIC)
    batch = next(iter(evaluation))
    evaluation.shutdown()
    assert (batch["theta"] == policy.search.mean.detach()).all()  # the mean, no exploration


@pytest.fixture
def fork_start_method():
    """Fork the workers (they inherit the imported modules: seconds instead of tens of seconds to start)."""
    previous = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method("fork", force=True)
    yield
    multiprocessing.set_start_method(previous, force=True)


def test_multiprocess_collector(fork_start_method):
    _collect_two_batches("multiprocess", num_workers=2)


def test_ray_collector():
    ray = pytest.importorskip("ray", reason="ray is in the 'distributed' extra")
    try:
        _collect_two_batches("ray", num_workers=2, ray_init_config={"num_cpus": 2, "include_dashboard": False})
    finally:
        ray.shutdown()


def test_collector_errors():
    policy = _policy()
    with pytest.raises(ValueError, match="backend must be one of"):
        make_collector(ENV_FN, policy, 4, backend="mpi")
    with pytest.raises(ValueError, match="multiple of workers \\* num_envs = 2 \\* 2"):
        make_collector(ENV_FN, policy, 6, backend="multiprocess")
    with pytest.raises(ValueError, match="total_batches"):
        make_collector(ENV_FN, policy, 4, total_batches=0)
