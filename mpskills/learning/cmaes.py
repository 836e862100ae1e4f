r"""CMA-ES (Hansen & Ostermeier 2001) through the ``cma`` package, behind the learners' ``ask``/``tell``/``update``."""

from __future__ import annotations

import importlib

import numpy as np
import torch

from ._base import Learner
from .episodes import EpisodeBatch


def _import_cma():
    """The ``cma`` module, imported on first use (an optional dependency)."""
    try:
        return importlib.import_module("cma")
    except ImportError as error:
        raise ImportError(
            "CMAES needs the optional 'cma' package (pycma): pip install 'mpskills[cma]' or pip install cma"
        ) from error


class CMAES(Learner):
    r"""CMA-ES on a ``GaussianSearch``: pycma's ``CMAEvolutionStrategy`` started at the search's mean and scale.

    ``sigma_0`` is the geometric mean of the search's stds and ``CMA_stds`` their ratios to it, so pycma starts
    from exactly ``N(mu, diag(sigma^2))``; a diagonal search runs separable CMA-ES (``CMA_diagonal``) so that
    its state is exactly representable. ``ask(n)`` returns pycma's samples as a torch ``[n, P]`` tensor
    (``n`` defaults to pycma's population size ``4 + floor(3 ln P)``); ``tell``/``update`` pass
    ``f_i = -R_i`` (pycma minimises) and then mirror pycma's state into the search: ``mu = m``,
    ``Sigma = sigma^2 D C D`` (``D`` the ``CMA_stds`` scaling). Invariant to the returns' scale and offset
    (rank-based). Randomness comes from the learner's own ``numpy.random.RandomState(seed)``, given to pycma as its
    ``randn`` (the ``generator`` of ``ask`` is not used): the same draws as pycma's ``seed`` option, which however
    seeds numpy's *global* generator, so that another CMAES or any ``np.random`` call between two asks changed them.
    ``state_dict()`` holds pycma's start and the history of its asks and tells (plain tensors: ``P`` floats per told
    episode); ``load_state_dict`` rebuilds pycma from that start and replays them, which restores its whole state
    (mean, step size, paths, covariance, sampler) bitwise, whatever search the learner was built from.

    An update without signal (all returns equal) is refused like every learner's (pycma is not told); one of fewer
    episodes than pycma's ``mu`` (half its population) is a ``ValueError``.

    Args:
        search: the ``GaussianSearch`` to improve (its scale is a buffer or a parameter; both are set).
        popsize: pycma's ``popsize`` (None: its default).
        seed: the seed of the learner's sampler (a positive int).
        options: further ``cma.CMAOptions``.
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    """

    def __init__(self, search, *, popsize: int | None = None, seed: int = 1, options: dict | None = None, **keys):
        _import_cma()
        if not getattr(search, "episodic", False) or not hasattr(search, "set_parameters"):
            raise ValueError(f"search must be an episodic search distribution (GaussianSearch), got {type(search).__name__}")
        super().__init__(search, **keys)
        if not isinstance(seed, int) or seed < 1:
            raise ValueError(f"seed must be a positive int, got {seed!r}")
        if popsize is not None and (not isinstance(popsize, int) or popsize < 2):
            raise ValueError(f"popsize must be an int >= 2 or None, got {popsize!r}")
        self.seed, self.options = seed, {**({} if popsize is None else {"popsize": popsize}), **(options or {})}
        mean, std = (t.detach().to("cpu", torch.float64).clone() for t in (search.mean, search.stddev))
        self._start(mean, std)

    def _start(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """A new pycma state at ``N(mean, diag(std^2))`` with a new sampler, and an empty history of its calls."""
        self.start_mean, self.start_std = mean, std
        self.random = np.random.RandomState(self.seed)
        sigma0 = float(std.log().mean().exp())
        # seed nan: pycma leaves numpy's global generator alone and draws from randn
        opts = {"seed": np.nan, "randn": self.random.randn, "CMA_stds": (std / sigma0).numpy(), "verbose": -9,
                "CMA_diagonal": self.policy.covariance == "diag", **self.options}
        self.es = _import_cma().CMAEvolutionStrategy(mean.numpy(), sigma0, opts)
        self.asked: list[int] = []  # the n of every ask (0: None, pycma's popsize)
        self.told: list[tuple[int, np.ndarray, list]] = []  # (asks before it, thetas [n, P], f [n]) of every tell

    def state_dict(self) -> dict:
        """pycma's start and the history of its asks and tells (plain tensors), from which ``load_state_dict``
        replays pycma's state exactly; and the adapted KL bound's state (see ``Learner``)."""
        p = self.start_mean.shape[0]
        return {**super().state_dict(), "start_mean": self.start_mean, "start_std": self.start_std,
                "asked": torch.tensor(self.asked, dtype=torch.int64),
                "told_after": torch.tensor([after for after, _, _ in self.told], dtype=torch.int64),
                "told_theta": torch.from_numpy(np.concatenate([x for _, x, _ in self.told] or [np.zeros((0, p))])),
                "told_f": torch.tensor([f for _, _, fs in self.told for f in fs], dtype=torch.float64),
                "told_sizes": torch.tensor([len(fs) for _, _, fs in self.told], dtype=torch.int64)}

    def load_state_dict(self, state) -> None:
        super().load_state_dict(state)
        self._start(state["start_mean"], state["start_std"])
        sizes = state["told_sizes"].tolist()
        tells = list(zip(state["told_after"].tolist(), state["told_theta"].split(sizes), state["told_f"].split(sizes)))
        for count in state["asked"].tolist():
            self._ask(count or None)
            while tells and tells[0][0] == len(self.asked):
                _, thetas, f = tells.pop(0)
                self._tell(thetas.numpy(), f.tolist())

    def _ask(self, n: int | None) -> list:
        solutions = self.es.ask(n)
        self.asked.append(0 if n is None else n)  # replayed as given
        return solutions

    def _tell(self, thetas: np.ndarray, f: list) -> None:
        self.es.tell(list(thetas), f)
        self.told.append((len(self.asked), thetas.copy(), f))

    @property
    def popsize(self) -> int:
        return int(self.es.popsize)

    def ask(self, n: int | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """pycma's next ``n`` (default ``popsize``) candidates as ``[n, P]`` in the search's dtype/device."""
        if n is not None and (not isinstance(n, int) or n < 1):
            raise ValueError(f"n must be a positive int or None, got {n!r}")
        mean = self.policy.mean
        return torch.as_tensor(np.stack(self._ask(n)), dtype=mean.dtype, device=mean.device)

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        thetas = batch.inputs.detach().to("cpu", torch.float64).numpy()
        mu = int(self.es.sp.weights.mu)
        if len(thetas) < mu:  # pycma's own refusal names neither the learner nor a remedy
            raise ValueError(f"CMAES needs at least mu = {mu} episodes per update (the parents of its population of "
                             f"{self.popsize}), got {len(thetas)}; collect more episodes or pass a smaller popsize")
        self._tell(thetas, (-batch.returns.detach().to("cpu", torch.float64)).tolist())
        search, es = self.policy, self.es
        old = [t.detach().clone() for t in search.distribution_parameters()]
        mean = torch.as_tensor(es.mean, dtype=search.mean.dtype, device=search.mean.device)
        if search.covariance == "diag":
            covariance = torch.as_tensor(np.asarray(es.stds) ** 2, dtype=mean.dtype, device=mean.device)
        else:
            scaling = np.asarray(es.sigma_vec.scaling) * np.ones(search.n_params)
            matrix = es.sigma**2 * np.outer(scaling, scaling) * es.sm.covariance_matrix
            covariance = torch.as_tensor(0.5 * (matrix + matrix.T), dtype=mean.dtype, device=mean.device)
        search.set_parameters(mean=mean, covariance=covariance)
        kl = search.kl_from_parameters(tuple(old), search.distribution_parameters())
        return {"kl": kl.item(), "sigma": float(es.sigma), "std_mean": search.stddev.mean().item()}
