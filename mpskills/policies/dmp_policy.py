"""A DMP executed on the robot by a joint-space controller, with episodic or per-step exploration."""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

_DETERMINISTIC = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)
_DMP_PARAMETERS = ("weights", "goal")
# controller model inputs -> the BatchedMujocoEnv observations (dynamics_observations=True) that carry them
_MODEL_KEYS = {"mass": "mass_matrix", "bias": "bias_forces"}


class _DMPExecution(nn.Module):
    """``(q, qd, time) -> torques`` (+ exploration outputs) for one time step of a batch of episodes."""

    def __init__(self, dmp, controller, dt, horizon, search, coupling_std, parameters, start_from_state, generator,
                 model_inputs):
        super().__init__()
        self.model_inputs = tuple(model_inputs)
        self.dmp, self.controller, self.search = dmp, controller, search
        self.dt, self.horizon = float(dt), int(horizon)
        self.parameters_explored = tuple(parameters)
        self.start_from_state, self.generator = start_from_state, generator
        if coupling_std is None:
            self.coupling_std = None
        else:
            self.register_buffer("coupling_std", torch.as_tensor(coupling_std, dtype=dmp.weights.dtype).expand(dmp.n_dofs).clone())
        self._reference = None  # Trajectory of the running episodes, [N, T, n_dofs] each
        self._theta = self._coupling = None

    # ------------------------------------------------------------------ parameters <-> theta
    def _shapes(self) -> list:
        d, b = self.dmp.n_dofs, self.dmp.n_basis
        return [(d, b) if name == "weights" else (d,) for name in self.parameters_explored]

    def mean_theta(self) -> torch.Tensor:
        """The DMP's own explored parameters flattened, ``[P]`` (weights row-major, then goal)."""
        return torch.cat([getattr(self.dmp, name).detach().reshape(-1) for name in self.parameters_explored])

    def unflatten(self, theta: torch.Tensor) -> dict:
        """``theta [*batch, P]`` -> rollout overrides ``{"weights": [*batch, n_dofs, n_basis], "goal": ...}``."""
        sizes = [math.prod(s) for s in self._shapes()]
        if theta.shape[-1] != sum(sizes):
            raise ValueError(f"theta must have shape [*batch, {sum(sizes)}], got {tuple(theta.shape)}")
        parts = theta.split(sizes, dim=-1)
        return {
            name: part.reshape(*theta.shape[:-1], *shape)
            for name, part, shape in zip(self.parameters_explored, parts, self._shapes())
        }

    # ------------------------------------------------------------------ episodes
    def _new_episodes(self, ids: torch.Tensor, q: torch.Tensor, qd: torch.Tensor, n_envs: int) -> None:
        """Sample the exploration of episodes ``ids`` (starting at ``q, qd`` ``[n, n_dofs]``) and precompute
        their reference with one batched rollout, on the DMP's device."""
        n, d, T = len(ids), self.dmp.n_dofs, self.horizon
        deterministic = exploration_type() in _DETERMINISTIC
        like = self.dmp.weights
        if self.search is None:
            theta = self.mean_theta().expand(n, -1)
        elif deterministic:
            theta = self.search.mean.detach().expand(n, -1)
        else:
            theta = self.search.sample(n, generator=self.generator).detach()
        theta = theta.to(like)
        overrides = self.unflatten(theta)
        if self.start_from_state:
            overrides.update(y0=q.to(like), yd0=qd.to(like))
        coupling = None
        if self.coupling_std is not None:
            noise = torch.randn(n, T, d, generator=self.generator, dtype=like.dtype, device=like.device)
            coupling = noise * (0.0 if deterministic else self.coupling_std)
            overrides["coupling"] = coupling
        with torch.no_grad():
            reference = self.dmp.rollout(T, self.dt, **overrides)
        self._store(ids, theta, coupling, reference, n_envs)

    def _store(self, ids, theta, coupling, reference, n_envs: int) -> None:
        """Write the new episodes' rows into the running buffers (allocated on the first batch)."""
        if self._reference is None or self._reference[0].shape[0] != n_envs:
            self._reference = [r.new_zeros(n_envs, *r.shape[1:]) for r in reference]
            self._theta = theta.new_zeros(n_envs, theta.shape[-1])
            if coupling is not None:
                self._coupling = coupling.new_zeros(n_envs, *coupling.shape[1:])
        for buffer, new in zip(self._reference, reference):
            buffer[ids] = new.to(buffer)
        self._theta[ids] = theta
        if coupling is not None:
            self._coupling[ids] = coupling

    # ------------------------------------------------------------------ one step
    def forward(self, q: torch.Tensor, qd: torch.Tensor, time: torch.Tensor, *model: torch.Tensor):
        if q.ndim != 2 or time.shape[0] != q.shape[0]:
            raise ValueError(f"expected one step of N episodes: q [N, n_dofs], time [N, 1]; got q {tuple(q.shape)}, "
                             f"time {tuple(time.shape)}")
        k = torch.round(time.reshape(-1) / self.dt).long().clamp(0, self.horizon - 1)
        new = k == 0
        if self._reference is None or self._reference[0].shape[0] != q.shape[0]:
            new = torch.ones_like(new)
        device = self.dmp.weights.device  # the episode buffers live with the DMP; q with the env
        if new.any():
            ids = new.nonzero().squeeze(-1)
            self._new_episodes(ids.to(device), q[ids], qd[ids], q.shape[0])
        rows, k = torch.arange(q.shape[0], device=device), k.to(device)
        q_ref, qd_ref, qdd_ref = (r[rows, k].to(q) for r in self._reference)
        with torch.no_grad():
            action = self.controller(q, qd, q_ref, qd_ref, qdd_ref, **dict(zip(self.model_inputs, model)))
        out = [action, self._theta.to(q.device, copy=True), q_ref]
        if self.coupling_std is not None:
            coupling = self._coupling[rows, k].to(q.device)
            out += [coupling, _normal_log_prob(coupling, self.coupling_std.to(coupling))]
        return tuple(out)


def _normal_log_prob(x: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """``sum_d log N(x_d; 0, std_d^2)``, ``[*batch, D] -> [*batch]``."""
    return (-0.5 * (x / std).square() - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)


class DMPPolicy(TensorDictModule):
    """A DMP's joint-space reference turned into torques by a joint controller, as a TorchRL policy.

    Episode ``i`` runs the reference ``(q_d, q'_d, q''_d)_k`` of the DMP (Peters & Schaal, ICONIP 2007,
    Sect. 2.1) rolled out once at the episode's first step (``"time" == 0``) for ``horizon`` steps of
    ``dt`` with one batched rollout for all starting episodes, from the measured ``q, q'`` when
    ``start_from_state``; step ``k = round(time / dt)`` applies ``u_k = controller(q, q', q_d, q'_d, q''_d)``.

    Exploration (both drawn at the episode's start; none under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` -- or MODE/MEAN -- which runs the mean):

    - episodic (``search``, a ``GaussianSearch`` over ``theta``): ``theta_i ~ N(mu, Sigma)`` once per
      episode, ``theta`` the flattened DMP ``parameters`` (weights row-major ``[n_dofs * n_basis]``, then
      the goal if listed); written as ``"theta"`` ``[N, P]`` at every step (constant within an episode);
      without ``search`` ``"theta"`` is the DMP's own parameters;
    - per-step (``coupling_std`` ``sigma``, scalar or ``[n_dofs]``): white Gaussian noise on the DMP's
      coupling term, ``tau z' = alpha_z (beta_z (g - y) - z) + f(x) + C_k``, ``C_k ~ N(0, sigma^2 I)``;
      writes ``"coupling"`` ``C_k`` ``[N, n_dofs]`` and ``"coupling_log_prob"``
      ``log N(C_k; 0, sigma^2 I)`` ``[N]``. The noise is open loop, so the reference with coupling is
      still rolled out once per episode.

    ``"q_ref"`` ``[N, n_dofs]`` (the reference position) is written too. ``dynamics="sim"`` feeds the
    controller the simulator's ``M``/``h`` (observations ``"mass_matrix"``/``"bias_forces"`` of an env
    made with ``dynamics_observations=True``) instead of the ``Robot``'s torch model (``"robot"``). Randomness comes from
    ``generator``, or from torch's global generator when it is ``None`` (as in collector worker
    processes, which TorchRL seeds per worker).

    Args:
        dmp: a ``mpskills.primitives.DMP`` with ``n_dofs`` = the robot's, no batch shape.
        controller: ``(q, qd, q_ref, qd_ref, qdd_ref) -> u``, e.g. ``PDGravityController``.
        dt, horizon: the environment's control period and episode length (``env.dt``, ``env.horizon``).
        search, coupling_std: the exploration (see above); at most one of them.
        parameters: the DMP parameters ``theta`` stands for, from ``("weights", "goal")``.
        dynamics: ``"robot"`` (torch rigid-body model) or ``"sim"`` (the env's MuJoCo model).
    """

    def __init__(
        self,
        dmp,
        controller,
        dt: float,
        horizon: int,
        *,
        search=None,
        coupling_std=None,
        parameters=("weights",),
        start_from_state: bool = True,
        generator: torch.Generator | None = None,
        dynamics: str = "robot",
    ):
        if dt <= 0 or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"dt must be > 0 and horizon a positive int, got {dt} and {horizon}")
        if search is not None and coupling_std is not None:
            raise ValueError("pass either search (episodic exploration) or coupling_std (per-step), not both")
        if not parameters or set(parameters) - set(_DMP_PARAMETERS) or len(set(parameters)) != len(parameters):
            raise ValueError(f"parameters must be distinct names from {_DMP_PARAMETERS}, got {parameters!r}")
        if dmp.batch_shape != ():
            raise ValueError(f"dmp must have no batch shape (one primitive for all episodes), got {tuple(dmp.batch_shape)}")
        if coupling_std is not None and (torch.as_tensor(coupling_std) <= 0).any():
            raise ValueError(f"coupling_std must be > 0, got {coupling_std}")
        if dynamics not in ("robot", "sim"):
            raise ValueError(f"dynamics must be 'robot' or 'sim', got {dynamics!r}")
        model_inputs = getattr(controller, "model_inputs", ()) if dynamics == "sim" else ()
        module = _DMPExecution(dmp, controller, dt, horizon, search, coupling_std, parameters, start_from_state,
                               generator, model_inputs)
        if search is not None and search.mean.shape[-1] != module.mean_theta().shape[-1]:
            raise ValueError(f"search must be over P = {module.mean_theta().shape[-1]} parameters, got {search.mean.shape[-1]}")
        out_keys = ["action", "theta", "q_ref"]
        if coupling_std is not None:
            out_keys += ["coupling", "coupling_log_prob"]
        in_keys = ["q", "qd", "time"] + [_MODEL_KEYS[name] for name in model_inputs]
        super().__init__(module, in_keys=in_keys, out_keys=out_keys)

    @property
    def dmp(self):
        return self.module.dmp

    @property
    def search(self):
        return self.module.search

    def unflatten(self, theta: torch.Tensor) -> dict:
        """``theta [*batch, P]`` -> ``{"weights": [*batch, n_dofs, n_basis], ("goal": [*batch, n_dofs])}``."""
        return self.module.unflatten(theta)

    def mean_theta(self) -> torch.Tensor:
        """The DMP's own explored parameters as one vector ``[P]`` (e.g. the mean of a new ``GaussianSearch``)."""
        return self.module.mean_theta()
