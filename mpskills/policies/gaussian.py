"""Step-based Gaussian exploration policy ``pi(a | s) = N(a; mu_phi(s), diag(sigma^2))`` around any mean module."""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from mpskills.random import STREAM_ACTION, keyed_normal, step_keys

from .normal import LOG_2PI, deterministic, diag_normal_kl, diag_normal_log_prob, diag_normal_metric, positive_std


class GaussianPolicy(TensorDictModuleBase):
    r"""Step-based Gaussian policy ``pi(a_t | s_t) = N(a_t; mu_phi(s_t), diag(sigma^2))`` around any mean module.

    Per-step exploration of Peters & Schaal (ICONIP 2007, sec. 2): the log-likelihood of an episode is
    ``log p(tau) = sum_t log pi(a_t | s_t) + const`` (the dynamics do not depend on the parameters), so
    its derivative is the sum of the per-step *compatible features*
    ``psi_t = grad_theta log pi(a_t | s_t)`` with
    ``log pi = -1/2 sum_d ((a_d - mu_d) / sigma_d)^2 - sum_d log sigma_d - D/2 log 2 pi``.

    The parameters are those of ``mean_module`` (prefix ``mean_module.``) and, with ``learn_std``,
    ``log_std`` (a scalar or ``[A]``). Every method is a plain function of the module's parameters, so
    ``torch.func.functional_call`` (per-sample gradients, Fisher-vector products) works through it.

    Args:
        mean_module: maps the tensors ``in_keys`` (in order) to the action mean ``[*batch, A]``.
        std: initial exploration standard deviation, a positive scalar or ``[A]``.
        in_keys: TensorDict keys fed to ``mean_module``.
        out_key: key the sampled action is written to; its log-probability goes to ``f"{out_key}_log_prob"``.
        learn_std: learn ``log_std`` (a Parameter) or keep it fixed (a buffer).

    Randomness (``forward``): ``a = mu_phi(s) + sigma * eps`` with ``eps`` standard normal ``[*batch, A]``, drawn

    - from the episode keys when the TensorDict carries ``"episode_key"`` (every ``mpskills.sim`` env writes it,
      with ``"time"``, the seconds since the episode's start) and no ``generator`` is passed: row ``i``'s
      ``eps = keyed_normal(step_keys(episode_key[i], time[i]), (A,), STREAM_ACTION)`` (``mpskills.random``),
      a function of that row's key and time alone, so ``mpskills.collect.make_collector`` gives the same
      episodes on every backend and split of the batch, and an episode is reproducible from ``(seed, episode)``.
      Different steps (times) and action dimensions draw independent numbers (different hashes).
      The step enters through the 64 bits of its time as a float64 rather than a step index ``round(t / dt)``,
      which would need the env's control period here: the env's clock is MuJoCo's own ``time``, a float64 made by
      the same IEEE additions of the timestep for an episode wherever it runs (each simulation's clock is
      its own, whichever rows step with it; a frozen, unstable row's is ``steps * dt``, the same everywhere
      too), and it reaches the policy copied or cast, never recomputed, so its bits do not depend on the
      backend, the worker or the batch split. An env built with another observation dtype (float32 casts the
      clock) or timestep draws other numbers;
    - from ``generator`` when one is passed (``torch.randn(..., generator=generator)``, as before);
    - from torch's global generator when the TensorDict has no ``"episode_key"`` (e.g. the learners'
      synthetic problems), also as before.

    Under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` (or MODE, MEAN; e.g. ``make_collector(...,
    exploration_type=ExplorationType.DETERMINISTIC)``, an evaluation) the action is the mean ``mu_phi(s)`` and
    nothing is drawn.

    An ``"episode_key"`` that is not int64 ``[*batch, 1]``, or one without a floating ``"time"`` ``[*batch, 1]``,
    raises a ``ValueError``.

    Shapes: observations ``[*batch, ...]``, actions ``[*batch, A]``, log-probabilities ``[*batch]``.
    """

    episodic = False  # one decision per step: the learners read [B, T] step TensorDicts

    def __init__(
        self,
        mean_module: nn.Module,
        std,
        *,
        in_keys: Sequence = ("observation",),
        out_key="action",
        learn_std: bool = True,
    ):
        super().__init__()
        if not isinstance(mean_module, nn.Module):
            raise ValueError(f"mean_module must be a torch.nn.Module, got {type(mean_module).__name__}")
        std = positive_std(std)
        if std.ndim > 1:
            raise ValueError(f"std must be a scalar or [A], got shape {tuple(std.shape)}")
        self.mean_module = mean_module
        self.in_keys = list(in_keys)
        self.out_key = out_key
        self.log_prob_key = f"{out_key}_log_prob" if isinstance(out_key, str) else "action_log_prob"
        self.out_keys = [out_key, self.log_prob_key]
        reference = next(iter(mean_module.parameters()), std)
        log_std = std.log().to(dtype=reference.dtype, device=reference.device)
        if learn_std:
            self.log_std = nn.Parameter(log_std)
        else:
            self.register_buffer("log_std", log_std)

    @property
    def std(self) -> torch.Tensor:
        """Exploration standard deviation ``sigma``, a scalar or ``[A]``."""
        return self.log_std.exp()

    def distribution_parameters(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The Gaussian's parameters ``(mu_phi(s) [*batch, A], sigma [*batch, A])`` for each step."""
        mean = self.mean_module(*(tensordict.get(key) for key in self.in_keys))
        return mean, self.std.expand_as(mean)

    @staticmethod
    def kl_from_parameters(old: tuple, new: tuple) -> torch.Tensor:
        """``KL(pi_old(.|s) || pi_new(.|s))`` per step from two ``distribution_parameters`` tuples, ``[*batch]``."""
        return diag_normal_kl(*old, *new)

    @staticmethod
    def fisher_metric(parameters: tuple, tangent: tuple) -> tuple[torch.Tensor, torch.Tensor]:
        """The Fisher metric in ``distribution_parameters`` coordinates applied to ``tangent`` (per step)."""
        return diag_normal_metric(parameters[1], tangent)

    def log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``log pi(a_t | s_t)`` of the actions stored under ``out_key``, ``[*batch]``."""
        mean, std = self.distribution_parameters(tensordict)
        return diag_normal_log_prob(tensordict.get(self.out_key), mean, std)

    def entropy(self, action_dim: int | None = None) -> torch.Tensor:
        """Entropy ``sum_d (1/2 log(2 pi e) + log sigma_d)``; a scalar ``std`` needs ``action_dim``."""
        log_std = self.log_std
        if log_std.ndim == 0:
            if action_dim is None:
                raise ValueError("action_dim is required for the entropy of a policy with a scalar std")
            log_std = log_std.expand(action_dim)
        return (0.5 * (LOG_2PI + 1.0) + log_std).sum()

    @staticmethod
    def _keyed_noise(tensordict: TensorDictBase, mean: torch.Tensor) -> torch.Tensor:
        """``eps`` ``[*batch, A]`` from the steps' ``"episode_key"`` and ``"time"`` (stream ``STREAM_ACTION``)."""
        rows = (*mean.shape[:-1], 1)
        key, time = tensordict.get("episode_key"), tensordict.get("time", None)
        if not isinstance(key, torch.Tensor) or key.dtype != torch.int64 or tuple(key.shape) != rows:
            raise ValueError(f"episode_key: expected an int64 tensor of shape {list(rows)} (the env's episode keys, "
                             f"one per row of the action mean {list(mean.shape)}), got "
                             f"{getattr(key, 'dtype', type(key).__name__)} of shape {list(getattr(key, 'shape', ()))}")
        if not isinstance(time, torch.Tensor) or not time.is_floating_point() or tuple(time.shape) != rows:
            got = f"{getattr(time, 'dtype', type(time).__name__)} of shape {list(getattr(time, 'shape', ()))}"
            raise ValueError(f"time: the keyed noise of a TensorDict with 'episode_key' needs each step's floating "
                             f"'time' of shape {list(rows)}, got {got}")
        keys = step_keys(key.reshape(-1), time.reshape(-1))
        noise = keyed_normal(keys, (mean.shape[-1],), STREAM_ACTION, dtype=mean.dtype)
        return noise.reshape(mean.shape).to(mean.device)

    def forward(self, tensordict: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
        """Sample ``a ~ N(mu_phi(s), sigma^2)`` (the mean under a deterministic exploration type) into ``out_key`` and
        its log-probability into ``log_prob_key``.

        The noise comes from the episode keys when ``tensordict`` has ``"episode_key"`` and ``generator`` is None,
        else from ``generator`` (torch's global generator when None); see the class docstring.
        """
        with torch.no_grad():
            mean, std = self.distribution_parameters(tensordict)
            if deterministic():
                noise = torch.zeros_like(mean)
            elif generator is None and "episode_key" in tensordict.keys():
                noise = self._keyed_noise(tensordict, mean)
            else:
                noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
            action = mean + std * noise
            tensordict.set(self.out_key, action)
            tensordict.set(self.log_prob_key, diag_normal_log_prob(action, mean, std))
        return tensordict
