"""The learners' interface: collector-shaped batches, configurable keys, CMA-ES through ask/tell, bitwise
reproducibility across processes, and an import of mpskills.learning that loads neither MuJoCo nor torchrl.envs."""

import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mpskills.learning import CMAES, ENAC, REPS, FiniteDifference, PolicyFunction, PoWER, Reinforce
from mpskills.learning.testing import QuadraticSearch
from mpskills.policies import GaussianPolicy, GaussianSearch

D64 = torch.float64


def _run_in_processes(code: str, n: int) -> list[str]:
    """Run ``code`` in ``n`` fresh Python processes at once; their standard outputs."""
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    processes = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, env=env) for _ in range(n)]
    outputs = []
    for process in processes:
        out, err = process.communicate(timeout=300)
        assert process.returncode == 0, err
        outputs.append(out)
    return outputs


_SEEDED_RUN = """
    import sys
    import torch
    import mpskills.learning
    print(sorted(m for m in sys.modules if m.split('.')[0] == 'mujoco' or m.startswith('torchrl.envs') or m == 'cma'))
    from mpskills.learning import ENAC, FiniteDifference
    from mpskills.policies import GaussianSearch
    torch.manual_seed(123)  # scramble the global state: only the explicit generator may matter
    hessian = torch.tensor([[3.0, 1.0, 0.0, 0.0], [1.0, 2.0, 0.5, 0.0], [0.0, 0.5, 1.0, 0.2], [0.0, 0.0, 0.2, 0.5]],
                           dtype=torch.float64)
    for cls in (ENAC, FiniteDifference):
        search = GaussianSearch(torch.zeros(4, dtype=torch.float64), 0.3)
        learner = cls(search)
        generator = torch.Generator().manual_seed(7)
        for _ in range(10):
            thetas = learner.ask(9, generator)
            d = thetas - 1.0
            learner.tell(thetas, -((d @ hessian) * d).sum(-1))
        print(cls.__name__, search.mean.detach().numpy().tobytes().hex())
"""


def test_enac_and_fd_bitwise_across_processes_and_import_hygiene():
    """Two fresh processes give bitwise the same ENAC and FD runs; ``import mpskills.learning`` alone loaded
    neither MuJoCo nor torchrl.envs (nor cma)."""
    first, second = _run_in_processes(_SEEDED_RUN, 2)
    assert first == second and first.count("\n") == 3
    lines = first.splitlines()
    assert lines[0] == "[]" and lines[1].startswith("ENAC ") and lines[2].startswith("FiniteDifference ")


def test_collector_batch_goes_to_an_episodic_update_unchanged():
    """A collector batch [B, T]: "theta" [B, T, P] constant in time and ("next", "reward") [B, T, 1]."""
    search = GaussianSearch(torch.zeros(3, dtype=D64), 0.5)
    thetas = search.sample(8, torch.Generator().manual_seed(0))
    rewards = -thetas.square()[:, None, :].expand(8, 5, 3).sum(-1, keepdim=True) / 5.0
    collected = TensorDict({"theta": thetas[:, None].expand(8, 5, 3), ("next", "reward"): rewards}, batch_size=[8, 5])
    for make in (ENAC, Reinforce, REPS, PoWER):
        by_update, by_tell = GaussianSearch(torch.zeros(3, dtype=D64), 0.5), GaussianSearch(torch.zeros(3, dtype=D64), 0.5)
        assert make(by_update).update(collected)["refused"] == 0.0
        make(by_tell).tell(thetas, rewards.sum((1, 2)))
        assert torch.equal(by_update.mean, by_tell.mean) and torch.equal(by_update.stddev, by_tell.stddev)
    varying = collected.clone()
    varying["theta"][0, 3] += 1.0
    with pytest.raises(ValueError, match="constant within each episode"):
        ENAC(search).update(varying)


def test_episode_keys_are_configurable():
    search = GaussianSearch(torch.zeros(3, dtype=D64), 0.5)
    thetas = search.sample(8, torch.Generator().manual_seed(0))
    returns = -(thetas - 1.0).square().sum(-1)
    custom = TensorDict({"params": thetas, "score": returns}, batch_size=[8])
    reference = GaussianSearch(torch.zeros(3, dtype=D64), 0.5)
    ENAC(reference).tell(thetas, returns)
    learner = ENAC(search, theta_key="params", return_key="score")
    assert learner.update(custom)["refused"] == 0.0 and torch.equal(search.mean, reference.mean)
    with pytest.raises(ValueError, match="'params'"):
        learner.update(TensorDict({"theta": thetas, "score": returns}, batch_size=[8]))
    stepped = TensorDict({"params": thetas[:, None].expand(8, 2, 3), ("next", "r"): returns[:, None, None].expand(8, 2, 1) / 2},
                         batch_size=[8, 2])
    other = GaussianSearch(torch.zeros(3, dtype=D64), 0.5)
    ENAC(other, theta_key="params", return_key="score", reward_key=("next", "r")).update(stepped)
    torch.testing.assert_close(other.mean, reference.mean, rtol=1e-12, atol=1e-12)


def test_the_policy_answers_whether_it_is_episodic():
    assert PolicyFunction(GaussianSearch(torch.zeros(2), 1.0)).episodic
    assert not PolicyFunction(GaussianPolicy(torch.nn.Linear(2, 1), 1.0)).episodic
    with pytest.raises(ValueError, match="search"):
        FiniteDifference(GaussianPolicy(torch.nn.Linear(2, 1), 1.0))
    with pytest.raises(TypeError, match="episodic"):
        Reinforce(GaussianPolicy(torch.nn.Linear(2, 1), 1.0)).ask(3)


@pytest.mark.parametrize("covariance", ["diag", "full"])
def test_cmaes_ask_tell_on_a_quadratic_mirrors_pycma(covariance):
    cma = pytest.importorskip("cma")
    hessian = torch.diag(torch.tensor([1.0, 4.0, 0.25, 2.0, 1.0], dtype=D64))
    quadratic = QuadraticSearch(torch.tensor([1.0, -2.0, 3.0, 0.5, -1.0], dtype=D64), hessian)
    search = GaussianSearch(torch.zeros(5, dtype=D64), torch.tensor([1.0, 1.0, 2.0, 0.5, 1.0], dtype=D64),
                            covariance=covariance)
    learner = CMAES(search, seed=3)
    assert learner.es.sigma == pytest.approx(float(torch.tensor([1.0, 1.0, 2.0, 0.5, 1.0]).log().mean().exp()))
    start = float(quadratic.returns(search.mean.detach()[None])[0])
    for _ in range(80):
        thetas = learner.ask()
        assert thetas.shape == (learner.popsize, 5) and thetas.dtype == D64
        assert learner.tell(thetas, quadratic.returns(thetas))["refused"] == 0.0
    np.testing.assert_array_equal(search.mean.detach().numpy(), learner.es.mean)
    np.testing.assert_allclose(search.stddev.numpy(), learner.es.stds, rtol=1e-10)
    final = float(quadratic.returns(search.mean.detach()[None])[0])
    assert start < -20 and final > -1e-6, (start, final)  # pycma's own optimum to 1e-6 of the start's 22
    assert isinstance(learner.es, cma.CMAEvolutionStrategy)


def test_cmaes_draws_from_its_own_seeded_generator():
    """Two CMAES(seed=3) on a 4-D Rosenbrock, run interleaved with np.random draws between their asks, each give
    pycma's own loop with seed=3 run alone (to 1e-12). pycma's seed option seeds numpy's global generator, which the
    other learner and the np.random calls advanced too: the interleaved runs ended ~0.1 from the lone one."""
    cma = pytest.importorskip("cma")
    std = np.array([0.05, 0.2, 1.0, 0.1])
    sigma0 = float(np.exp(np.log(std).mean()))
    es = cma.CMAEvolutionStrategy(np.zeros(4), sigma0, {"seed": 3, "CMA_stds": std / sigma0, "verbose": -9,
                                                        "CMA_diagonal": True})
    for _ in range(30):
        x = es.ask()
        es.tell(x, [float(_rosenbrock(torch.as_tensor(xi))) for xi in x])
    searches = [GaussianSearch(torch.zeros(4, dtype=D64), torch.as_tensor(std)) for _ in range(2)]
    learners = [CMAES(search, seed=3) for search in searches]
    for _ in range(30):
        for learner in learners:
            np.random.rand(3)
            thetas = learner.ask()
            learner.tell(thetas, -_rosenbrock(thetas))
    for search in searches:  # to round-off: pycma takes its own sampled arrays back in the reference loop
        np.testing.assert_allclose(search.mean.detach().numpy(), es.mean, rtol=1e-12, atol=0)


def test_cmaes_refuses_fewer_episodes_than_its_parents():
    """pycma refuses a generation of fewer solutions than mu (half of its population of 8 here, as its own rule says);
    the learner says so by name before pycma is told anything, and mu episodes are an update."""
    pytest.importorskip("cma")
    search = GaussianSearch(torch.zeros(4, dtype=D64), 0.1)
    learner = CMAES(search, seed=1)
    assert (learner.popsize, int(learner.es.sp.weights.mu)) == (8, 4)
    before = search.mean.detach().clone()
    for n in (2, 3):
        thetas = learner.ask(n)
        with pytest.raises(ValueError, match=f"CMAES needs at least mu = 4 episodes per update .* got {n}"):
            learner.tell(thetas, -(thetas**2).sum(-1))
        assert torch.equal(search.mean.detach(), before) and learner.told == []
    thetas = learner.ask(4)
    assert learner.tell(thetas, -(thetas**2).sum(-1))["refused"] == 0.0


def _rosenbrock(x):
    return (100 * (x[..., 1:] - x[..., :-1] ** 2) ** 2 + (1 - x[..., :-1]) ** 2).sum(-1)


@pytest.mark.parametrize("covariance", ["diag", "full"])
def test_cmaes_resumed_from_its_state_dict_continues_the_uninterrupted_run(tmp_path, covariance):
    """A run cut after 5 generations (one refused, all returns equal) and resumed from the search's and the learner's
    state dicts (torch.save, torch.load(weights_only=True)) into a CMAES built from the restored search ends where the
    uninterrupted 12 generations end, bitwise. Before, CMAES's state held no pycma state: the resumed pycma restarted
    at the search's mean and stds with fresh paths and step size (0.23 off after 5 more generations on a quadratic)."""
    pytest.importorskip("cma")

    def generation(learner, index):
        thetas = learner.ask()
        returns = torch.full((thetas.shape[0],), -1.0, dtype=D64) if index == 3 else -_rosenbrock(thetas)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            learner.tell(thetas, returns)

    def new_search():
        return GaussianSearch(torch.zeros(4, dtype=D64), torch.tensor([0.05, 0.2, 1.0, 0.1], dtype=D64),
                              covariance=covariance)

    search = new_search()
    learner = CMAES(search, seed=3)
    for index in range(12):
        generation(learner, index)
        if index == 4:
            torch.save({"search": search.state_dict(), "learner": learner.state_dict()}, tmp_path / "cut.pt")
    saved = torch.load(tmp_path / "cut.pt", weights_only=True)
    resumed_search = new_search()
    resumed_search.load_state_dict(saved["search"])
    resumed = CMAES(resumed_search, seed=3)
    resumed.load_state_dict(saved["learner"])
    for index in range(5, 12):
        generation(resumed, index)
    for key, value in search.state_dict().items():
        assert torch.equal(resumed_search.state_dict()[key], value), key
    torch.testing.assert_close(resumed.ask(), learner.ask(), rtol=0, atol=0)
