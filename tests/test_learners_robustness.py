"""Every learner refuses an update without signal; bad inputs to ask/tell/update raise clear errors or are cast."""

import warnings

import pytest
import torch
from tensordict import TensorDict

from mpskills.learning import CMAES, ENAC, GPOMDP, REPS, RWR, FiniteDifference, NaturalPG, PoWER, Reinforce
from mpskills.policies import GaussianSearch

D64 = torch.float64
P = 3

LEARNERS = {
    "FiniteDifference": FiniteDifference,
    "Reinforce": Reinforce,
    "GPOMDP": GPOMDP,
    "NaturalPG": NaturalPG,
    "ENAC": ENAC,
    "RWR": RWR,
    "PoWER": PoWER,
    "REPS": REPS,
    "CMAES": lambda search: CMAES(search, popsize=8),
}


def _setup(name):
    search = GaussianSearch(torch.linspace(-1.0, 1.0, P, dtype=D64), 0.5)
    learner = LEARNERS[name](search)
    thetas = learner.ask(8, torch.Generator().manual_seed(0))
    return search, learner, thetas


def _tell_refused(learner, thetas, returns):
    """``tell`` that must be refused with exactly one RuntimeWarning; returns the statistics."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        stats = learner.tell(thetas, returns)
    assert [w.category for w in caught] == [RuntimeWarning], [str(w.message) for w in caught]
    assert "refused" in str(caught[0].message)
    return stats


@pytest.mark.parametrize("name", list(LEARNERS))
@pytest.mark.parametrize("case", ["equal", "round_off", "overflow"])
def test_no_signal_and_overflowing_returns_are_refused(name, case):
    search, learner, thetas = _setup(name)
    before = {k: v.clone() for k, v in search.state_dict().items()}
    returns = {
        "equal": torch.full((8,), -3.0, dtype=D64),
        "round_off": 1e6 + 1e-11 * torch.arange(8, dtype=D64),  # differences at the 1e-17 relative level
        "overflow": 1e300 * -(thetas.square().sum(-1) + 1.0),
    }[case]
    stats = _tell_refused(learner, thetas, returns)
    assert stats["refused"] == 1.0 and learner.last_refusal
    for key, value in search.state_dict().items():
        assert torch.equal(value, before[key]), f"{name} changed {key}"
    assert all(isinstance(v, float) for v in stats.values())


@pytest.mark.parametrize("name", ["FiniteDifference", "Reinforce", "GPOMDP", "NaturalPG", "ENAC", "RWR", "REPS"])
def test_one_episode_is_refused_by_batch_learners(name):
    search, learner, thetas = _setup(name)
    stats = _tell_refused(learner, thetas[:1], torch.tensor([1.0], dtype=D64))
    assert stats["refused"] == 1.0 and stats["return_std"] == 0.0 and "one episode" in learner.last_refusal


@pytest.mark.parametrize("name", list(LEARNERS))
def test_float32_and_list_returns_are_cast(name):
    search, learner, thetas = _setup(name)
    returns = -(thetas - 0.3).square().sum(-1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert learner.tell(thetas, returns.float())["refused"] == 0.0
        assert search.mean.dtype == D64
        more = learner.ask(8, torch.Generator().manual_seed(1))
        assert learner.tell(more.tolist(), (-(more - 0.3).square().sum(-1)).tolist())["refused"] == 0.0


@pytest.mark.parametrize("name", list(LEARNERS))
def test_list_returns_keep_the_precision_of_the_policy_dtype(name):
    """Returns 1e4 - 1e-3 ||theta - 0.3||^2 told as a Python list to a float64 search give the update of the float64
    tensor, bitwise: the list was read as float32 first (ulp 1e-3 at 1e4), which erased the signal (every learner's
    30-update run on a 2-D quadratic had 8-25 updates refused as 'no signal' and ended 40-1000x farther from the
    optimum)."""
    searches = []
    for as_list in (False, True):
        search, learner, thetas = _setup(name)
        returns = 1e4 - 1e-3 * (thetas - 0.3).square().sum(-1)
        assert learner.tell(thetas.tolist(), returns.tolist() if as_list else returns)["refused"] == 0.0
        searches.append(search.state_dict())
    for key, value in searches[0].items():
        assert torch.equal(value, searches[1][key]), key


@pytest.mark.parametrize("name", list(LEARNERS))
def test_bad_shapes_and_zero_episodes_name_the_argument(name):
    search, learner, thetas = _setup(name)
    with pytest.raises(ValueError, match="thetas"):
        learner.tell(thetas[:0], torch.zeros(0, dtype=D64))
    with pytest.raises(ValueError, match="thetas"):
        learner.tell(thetas[0], torch.zeros(1, dtype=D64))
    with pytest.raises(ValueError, match="returns"):
        learner.tell(thetas, torch.zeros(5, dtype=D64))
    with pytest.raises(ValueError, match="episodes"):
        learner.update(TensorDict({"theta": thetas[:0], "return": torch.zeros(0, dtype=D64)}, batch_size=[0]))
    with pytest.raises(ValueError, match="episodes"):
        learner.update({"theta": thetas})
    with pytest.raises(ValueError, match="theta"):
        learner.update(TensorDict({"theta": thetas[:, :2], "return": torch.zeros(8, dtype=D64)}, batch_size=[8]))


def test_power_pool_without_signal_is_refused():
    search = GaussianSearch(torch.zeros(2, dtype=D64), 1.0)
    learner = PoWER(search)
    learner.tell(learner.ask(1), torch.tensor([2.0], dtype=D64))  # the mean's rollout: recorded, no update
    assert torch.equal(search.mean.detach(), torch.zeros(2, dtype=D64))
    stats = _tell_refused(learner, learner.ask(1, torch.Generator().manual_seed(0)), torch.tensor([2.0], dtype=D64))
    assert stats["refused"] == 1.0 and torch.equal(search.mean.detach(), torch.zeros(2, dtype=D64))


def test_cmaes_missing_package_names_the_extra(monkeypatch):
    import builtins
    import importlib

    real = importlib.import_module

    def fake(name, *args):
        if name == "cma":
            raise ImportError("No module named 'cma'")
        return real(name, *args)

    monkeypatch.setattr(importlib, "import_module", fake)
    with pytest.raises(ImportError, match=r"mpskills\[cma\]"):
        CMAES(GaussianSearch(torch.zeros(2, dtype=D64), 1.0))
    assert builtins  # the real import machinery is untouched
