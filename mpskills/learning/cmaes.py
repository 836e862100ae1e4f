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
    Its state is in ``state_dict()``; pycma's own (mean, step size, paths, covariance) is not, so a CMAES built
    again from a saved search restarts pycma at the search's mean and stds.

    An update without signal (all returns equal) is refused like every learner's (pycma is not told).

    Args:
        search: the ``GaussianSearch`` to improve (its scale is a buffer or a parameter; both are set).
        popsize: pycma's ``popsize`` (None: its default).
        seed: the seed of the learner's sampler (a positive int).
        options: further ``cma.CMAOptions``.
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    """

    def __init__(self, search, *, popsize: int | None = None, seed: int = 1, options: dict | None = None, **keys):
        cma = _import_cma()
        if not getattr(search, "episodic", False) or not hasattr(search, "set_parameters"):
            raise ValueError(f"search must be an episodic search distribution (GaussianSearch), got {type(search).__name__}")
        super().__init__(search, **keys)
        if not isinstance(seed, int) or seed < 1:
            raise ValueError(f"seed must be a positive int, got {seed!r}")
        if popsize is not None and (not isinstance(popsize, int) or popsize < 2):
            raise ValueError(f"popsize must be an int >= 2 or None, got {popsize!r}")
        std = search.stddev.detach().to("cpu", torch.float64).numpy()
        sigma0 = float(np.exp(np.log(std).mean()))
        self.random = np.random.RandomState(seed)
        # seed nan: pycma leaves numpy's global generator alone and draws from randn
        opts = {"seed": np.nan, "randn": self.random.randn, "CMA_stds": std / sigma0, "verbose": -9,
                "CMA_diagonal": search.covariance == "diag",
                **({} if popsize is None else {"popsize": popsize}), **(options or {})}
        self.es = cma.CMAEvolutionStrategy(search.mean.detach().to("cpu", torch.float64).numpy(), sigma0, opts)

    def state_dict(self) -> dict:
        """The adapted KL bound's state (see ``Learner``) and the sampler's ``random_state`` (plain tensors and numbers)."""
        _, keys, position, has_gauss, cached = self.random.get_state()
        return {**super().state_dict(), "random_state": {"keys": torch.from_numpy(keys.astype(np.int64)),
                                                         "pos": int(position), "has_gauss": int(has_gauss),
                                                         "cached_gaussian": float(cached)}}

    def load_state_dict(self, state) -> None:
        super().load_state_dict(state)
        random = state["random_state"]
        self.random.set_state(("MT19937", random["keys"].numpy().astype(np.uint32), int(random["pos"]),
                               int(random["has_gauss"]), float(random["cached_gaussian"])))

    @property
    def popsize(self) -> int:
        return int(self.es.popsize)

    def ask(self, n: int | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """pycma's next ``n`` (default ``popsize``) candidates as ``[n, P]`` in the search's dtype/device."""
        if n is not None and (not isinstance(n, int) or n < 1):
            raise ValueError(f"n must be a positive int or None, got {n!r}")
        mean = self.policy.mean
        return torch.as_tensor(np.stack(self.es.ask(n)), dtype=mean.dtype, device=mean.device)

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        thetas = batch.inputs.detach().to("cpu", torch.float64).numpy()
        self.es.tell(list(thetas), (-batch.returns.detach().to("cpu", torch.float64)).tolist())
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
