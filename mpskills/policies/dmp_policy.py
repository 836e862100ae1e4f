"""A motor primitive executed on the robot by a controller, with episodic or per-step exploration.

One execution and exploration path for every skill (Peters & Schaal, ICONIP 2007, Sect. 2 and Fig. 1): the
primitive is rolled out once per episode, its reference is executed step by step by a controller, and the
exploration is drawn at the episode's start. ``DMPPolicy`` runs a joint-space ``DMP`` through a joint
controller; ``mpskills.policies.TaskSpaceDMPPolicy`` runs an end-effector primitive through an operational-space
controller. Both are ``_SkillPolicy`` with another executor.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, skip_existing
from torch import nn

from mpskills.random import STREAM_COUPLING, keyed_normal

from .normal import deterministic, diag_normal_log_prob, positive_std

_DYNAMICS = ("robot", "sim")


class _JointExecutor(nn.Module):
    """Joint-space reference ``(q_d, q'_d, q''_d)_k`` -> ``u_k = controller(q, q', q_d, q'_d, q''_d)``; writes ``"q_ref"``."""

    reference_keys = ("q_ref",)

    def __init__(self, controller):
        super().__init__()
        self.controller = controller

    def coupling_width(self, primitive) -> int:
        return primitive.n_dofs

    def start(self, q: torch.Tensor, qd: torch.Tensor, primitive) -> dict:
        return {"y0": q, "yd0": qd}

    def forward(self, q, qd, reference, k, model: dict):
        pos, vel, acc = reference
        return self.controller(q, qd, pos, vel, acc, **model), pos


class _SkillExecution(nn.Module):
    """``(q, qd, time, episode, episode_key, *model) -> torques`` (+ exploration and reference outputs) for one step
    of a batch of episodes (``episode``/``episode_key`` ``[N, 1]`` or None)."""

    def __init__(self, primitive, executor, dt, horizon, search, coupling_std, parameters, start_from_state, generator,
                 model_inputs):
        super().__init__()
        self.model_inputs = tuple(model_inputs)
        self.primitive, self.executor, self.search = primitive, executor, search
        if parameters is not None:
            primitive.parameter_names = parameters
        self.dt, self.horizon = float(dt), int(horizon)
        self.start_from_state, self.generator = start_from_state, generator
        like = self._like()
        if coupling_std is None:
            self.coupling_std = None
        else:
            width = executor.coupling_width(primitive)
            self.register_buffer("coupling_std", torch.as_tensor(coupling_std, dtype=like.dtype).expand(width).clone())
        # the rollout of the running episodes: its tensors [N, T, d_j] side by side in one [N, T, sum d_j] buffer, so
        # that one gather reads a step of all of them
        self._reference = self._widths = self._rows = None
        self._theta = self._coupling = None

    def _like(self) -> torch.Tensor:
        """A tensor of the primitive's dtype and device."""
        return next(self.primitive.parameters())

    # ------------------------------------------------------------------ episodes
    def _new_episodes(self, ids: torch.Tensor, q: torch.Tensor, qd: torch.Tensor, n_envs: int,
                      episodes: torch.Tensor | None, keys: torch.Tensor | None) -> None:
        """Sample the exploration of episodes ``ids`` (starting at ``q, qd`` ``[n, n_dofs]``; global numbers and keys
        ``episodes, keys`` ``[n]`` or None) and precompute their reference with one batched rollout, on the
        primitive's device."""
        n, T = len(ids), self.horizon
        mean_only = deterministic()
        like = self._like()
        if self.search is None:
            theta = self.primitive.get_parameters().expand(n, -1)
        elif mean_only:
            theta = self.search.mean.detach().expand(n, -1)
        elif keys is not None:
            theta = self.search.sample_keyed(keys, episodes).detach()
        else:
            theta = self.search.sample(n, generator=self.generator).detach()
        theta = theta.to(like)
        overrides = self.primitive.unflatten(theta)
        if self.start_from_state:
            overrides.update(self.executor.start(q.to(like), qd.to(like), self.primitive))
        coupling = None
        if self.coupling_std is not None:
            width = self.coupling_std.shape[0]
            if keys is None:
                noise = torch.randn(n, T, width, generator=self.generator, dtype=like.dtype, device=like.device)
            else:
                noise = keyed_normal(keys, (T, width), STREAM_COUPLING, dtype=like.dtype)
            coupling = noise * (0.0 if mean_only else self.coupling_std)
            overrides["coupling"] = coupling
        with torch.no_grad():
            reference = self.primitive.rollout(T, self.dt, **overrides)
        self._store(ids, theta, coupling, tuple(reference), n_envs)

    def _store(self, ids, theta, coupling, reference, n_envs: int) -> None:
        """Write the new episodes' rows into the running buffers (allocated on the first batch)."""
        packed = torch.cat(reference, -1)
        if self._reference is None or self._reference.shape[0] != n_envs:
            self._reference = packed.new_zeros(n_envs, *packed.shape[1:])
            self._widths = [r.shape[-1] for r in reference]
            self._rows = torch.arange(n_envs, device=packed.device)
            self._theta = theta.new_zeros(n_envs, theta.shape[-1])
            if coupling is not None:
                self._coupling = coupling.new_zeros(n_envs, *coupling.shape[1:])
        # every running buffer is replaced, never written in place: a step outputs ``_theta`` itself (see forward), and
        # a policy sent to worker processes has its tensors in shared memory, so that a write in place into the
        # buffers it arrived with would reach every worker's episodes
        self._reference = self._reference.index_put((ids,), packed.to(self._reference))
        self._theta = self._theta.index_put((ids,), theta)
        if coupling is not None:
            self._coupling = self._coupling.index_put((ids,), coupling.to(self._coupling))

    # ------------------------------------------------------------------ one step
    def forward(self, q: torch.Tensor, qd: torch.Tensor, time: torch.Tensor, episode: torch.Tensor | None,
                episode_key: torch.Tensor | None, *model: torch.Tensor):
        if q.ndim != 2 or time.shape[0] != q.shape[0]:
            raise ValueError(f"expected one step of N episodes: q [N, n_dofs], time [N, 1]; got q {tuple(q.shape)}, "
                             f"time {tuple(time.shape)}")
        k = torch.round(time.reshape(-1) / self.dt).long().clamp_(0, self.horizon - 1)
        new = k == 0
        if self._reference is None or self._reference.shape[0] != q.shape[0]:
            new = torch.ones_like(new)
        if new.any():  # the one host sync of a step: which episodes start
            device = self._like().device  # the episode buffers live with the primitive; q with the env
            ids = new.nonzero().squeeze(-1)
            numbered = [None if x is None else x[ids].reshape(-1).to(device) for x in (episode, episode_key)]
            self._new_episodes(ids.to(device), q[ids], qd[ids], q.shape[0], *numbered)
        # on one device (and dtype) every .to() below returns its tensor itself
        rows, k = self._rows, k.to(self._rows.device)
        step = self._reference[rows, k].to(q)  # [N, sum d_j]: one gather for the whole reference
        with torch.no_grad():
            action, *shown = self.executor(q, qd, step.split_with_sizes(self._widths, -1), k,
                                           dict(zip(self.model_inputs, model)))
        # theta [N, P]: the running episodes' own tensor (replaced, never changed in place, when episodes start)
        out = [action, self._theta.to(q.device), *shown]
        if self.coupling_std is not None:
            coupling = self._coupling[rows, k].to(q.device)
            out += [coupling, diag_normal_log_prob(coupling, 0.0, self.coupling_std.to(coupling))]
        return tuple(out)


class _SkillPolicy(TensorDictModule):
    """A primitive's reference executed by ``executor`` with episodic or per-step exploration (see ``DMPPolicy``)."""

    def __init__(self, primitive, executor, dt, horizon, *, search, coupling_std, parameters, start_from_state,
                 generator, dynamics):
        if not 0 < float(dt) < float("inf") or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"dt must be finite and > 0 and horizon a positive int, got {dt} and {horizon}")
        if search is not None and coupling_std is not None:
            raise ValueError("pass either search (episodic exploration) or coupling_std (per-step), not both")
        if getattr(primitive, "batch_shape", ()) != ():
            raise ValueError(f"primitive must have no batch shape (one for all episodes), got {tuple(primitive.batch_shape)}")
        if coupling_std is not None:
            shape, width = positive_std(coupling_std, "coupling_std").shape, executor.coupling_width(primitive)
            if len(shape) > 1 or len(shape) == 1 and shape[0] != width:
                raise ValueError(f"coupling_std: expected a scalar or [{width}] (the coupling term's width), got shape "
                                 f"{tuple(shape)}")
        if dynamics not in _DYNAMICS:
            raise ValueError(f"dynamics must be one of {_DYNAMICS}, got {dynamics!r}")
        model_inputs = getattr(executor.controller, "model_inputs", ()) if dynamics == "sim" else ()
        if dynamics == "sim" and not model_inputs:
            raise ValueError(f"dynamics='sim': the controller {type(executor.controller).__name__} takes no model inputs")
        module = _SkillExecution(primitive, executor, dt, horizon, search, coupling_std, parameters, start_from_state,
                                 generator, model_inputs)
        if search is not None and search.mean.shape[-1] != primitive.n_parameters:
            raise ValueError(f"search must be over P = {primitive.n_parameters} parameters, got {search.mean.shape[-1]}")
        out_keys = ["action", "theta", *executor.reference_keys]
        if coupling_std is not None:
            out_keys += ["coupling", "coupling_log_prob"]
        # "episode"/"episode_key" are optional inputs (None when absent): the env's keys, when there, fix the draws
        super().__init__(module, in_keys=["q", "qd", "time", "episode", "episode_key", *model_inputs], out_keys=out_keys)

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        """One step: ``in_keys`` read from ``tensordict`` (absent optional ones as None), ``out_keys`` written into it.
        Read and written directly: ``TensorDictModule.forward``'s generic path (dispatch on keyword tensors, nested-key
        unravelling, the skip-existing mode, a validation of every output) costs more per step than the step's control
        law. Other call forms, other tensordict types and ``set_skip_existing(True)`` go through it."""
        if args or kwargs or type(tensordict) is not TensorDict or skip_existing():
            return super().forward(tensordict, *args, **kwargs)
        # the in_keys are flat strings: read without get's key unravelling (7 us -> 1 us a step for 7 keys)
        outputs = self.module(*[tensordict._get_str(key, None) for key in self.in_keys])
        for key, value in zip(self.out_keys_source, outputs, strict=True):
            # the step's own tensors, of batch N on the inputs' device: set without TensorDict's validation
            tensordict._set_str(key, value, inplace=False, validated=True)
        return tensordict

    @property
    def primitive(self):
        return self.module.primitive

    @property
    def controller(self):
        return self.module.executor.controller

    @property
    def search(self):
        return self.module.search

    @property
    def episode_reference(self) -> tuple | None:
        """The primitive's rollout of the episodes last run (a ``Trajectory``-like tuple of ``[N, T, ...]`` tensors,
        e.g. ``(pos, vel, acc)``), None before the first step."""
        module = self.module
        return None if module._reference is None else tuple(module._reference.split(module._widths, -1))

    def unflatten(self, theta: torch.Tensor) -> dict:
        """``theta [*batch, P]`` -> the primitive's rollout overrides, e.g. ``{"weights": [*batch, n_dofs, n_basis]}``."""
        return self.primitive.unflatten(theta)

    def mean_theta(self) -> torch.Tensor:
        """The primitive's own explored parameters as one vector ``[P]`` (e.g. the mean of a new ``GaussianSearch``)."""
        return self.primitive.get_parameters()

    def save(self, path, *, task: str | None = None, env_kwargs: dict | None = None, metadata: dict | None = None):
        """Write this skill to a file that a new process loads without running code (``save_skill``); returns the path."""
        from .skill_file import save_skill  # the skill file knows every policy class: imported on use

        return save_skill(path, self, task=task, env_kwargs=env_kwargs, metadata=metadata)

    @classmethod
    def load(cls, path, *, map_location=None):
        """The policy of a skill file (``load_skill(path).policy``); ValueError if the file holds another class."""
        from .skill_file import load_skill

        policy = load_skill(path, map_location=map_location).policy
        if not isinstance(policy, cls):
            raise ValueError(f"path: {str(path)!r} holds a {type(policy).__name__}, not a {cls.__name__}")
        return policy


class DMPPolicy(_SkillPolicy):
    """A DMP's joint-space reference turned into torques by a joint controller, as a TorchRL policy.

    Episode ``i`` runs the reference ``(q_d, q'_d, q''_d)_k`` of the DMP (Peters & Schaal, ICONIP 2007,
    Sect. 2.1) rolled out once at the episode's first step (``"time" == 0``) for ``horizon`` steps of
    ``dt`` with one batched rollout for all starting episodes, from the measured ``q, q'`` when
    ``start_from_state``; step ``k = round(time / dt)`` applies ``u_k = controller(q, q', q_d, q'_d, q''_d)``.

    Exploration (both drawn at the episode's start; none under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` -- or MODE/MEAN -- which runs the mean):

    - episodic (``search``, a ``GaussianSearch`` over ``theta``): ``theta_i ~ N(mu, Sigma)`` once per
      episode, ``theta`` the primitive's flat parameters (``get_parameters()``/``unflatten(theta)`` of
      ``mpskills.primitives``: for a DMP the weights row-major ``[n_dofs * n_basis]``, then the goal if listed); written as ``"theta"`` ``[N, P]`` at every step (constant within an episode: the same tensor, to be read, not written to);
      without ``search`` ``"theta"`` is the DMP's own parameters;
    - per-step (``coupling_std`` ``sigma``, scalar or ``[n_dofs]``): white Gaussian noise on the DMP's
      coupling term, ``tau z' = alpha_z (beta_z (g - y) - z) + f(x) + C_k``, ``C_k ~ N(0, sigma^2 I)``;
      writes ``"coupling"`` ``C_k`` ``[N, n_dofs]`` and ``"coupling_log_prob"``
      ``log N(C_k; 0, sigma^2 I)`` ``[N]``. The noise is open loop, so the reference with coupling is
      still rolled out once per episode.

    ``"q_ref"`` ``[N, n_dofs]`` (the reference position) is written too. ``dynamics="sim"`` feeds the
    controller the simulator's model (the observations ``"mass_matrix"``/``"bias_forces"`` of an env made
    with ``dynamics_observations=True``, the controller's ``model_inputs``; see :mod:`mpskills.control`),
    which includes any tool the scene mounts on the robot, instead of the ``Robot``'s torch model
    (``"robot"``).

    Randomness: when the input carries ``"episode_key"`` (every ``mpskills.sim`` env writes it) the
    exploration of episode ``i`` is drawn from its key: ``theta_i = search.sample_keyed(keys, episodes)``
    (stream ``STREAM_EXPLORATION``) and ``C_k`` from stream ``STREAM_COUPLING`` (``mpskills.random``), so an
    episode explores the same in any process, batch split or device, and ``generator`` is unused. Without
    keys the draws come from ``generator``, or from torch's global generator when it is ``None``.

    Args:
        dmp: a ``mpskills.primitives.DMP`` with ``n_dofs`` = the robot's, no batch shape.
        controller: ``(q, qd, q_ref, qd_ref, qdd_ref) -> u``, e.g. ``PDGravityController``.
        dt, horizon: the environment's control period and episode length (``env.dt``, ``env.horizon``).
        search, coupling_std: the exploration (see above); at most one of them.
        parameters: the DMP parameters ``theta`` stands for, from ``("weights", "goal")``: sets the primitive's
            ``parameter_names`` (its flat-parameter interface); ``None`` keeps them (default ``("weights",)``).
        dynamics: ``"robot"`` (torch rigid-body model) or ``"sim"`` (the env's MuJoCo model).
    """

    def __init__(self, dmp, controller, dt: float, horizon: int, *, search=None, coupling_std=None,
                 parameters=None, start_from_state: bool = True, generator: torch.Generator | None = None,
                 dynamics: str = "robot"):
        robot = getattr(controller, "robot", None)
        if robot is not None and getattr(dmp, "n_dofs", robot.n_dofs) != robot.n_dofs:
            raise ValueError(f"dmp: expected n_dofs = the robot's {robot.n_dofs}, got a DMP of {dmp.n_dofs} DoFs")
        super().__init__(dmp, _JointExecutor(controller), dt, horizon, search=search, coupling_std=coupling_std,
                         parameters=parameters, start_from_state=start_from_state, generator=generator,
                         dynamics=dynamics)

    @property
    def dmp(self):
        return self.primitive
