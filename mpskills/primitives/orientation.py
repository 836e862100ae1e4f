"""Unit-quaternion dynamic movement primitives (Ude, Nemec, Petric & Morimoto, ICRA 2014) as a batched,
differentiable torch module."""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import torch
from torch import nn

from .dmp import _DiscretePrimitive, _factory, _work_dtype
from .imitation import check_demonstration, finite_difference
from .parameters import _copy_into
from .quaternion import (
    quat_conjugate,
    quat_continuous,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_normalise,
)


class OrientationTrajectory(NamedTuple):
    """Orientations `quat [*batch, T, 4]` (unit, `(w, x, y, z)`), world-frame angular velocities
    `omega [*batch, T, 3]` and angular accelerations `omega_dot [*batch, T, 3]` of a rollout."""

    quat: torch.Tensor
    omega: torch.Tensor
    omega_dot: torch.Tensor


def _identity(factory: dict) -> torch.Tensor:
    return torch.tensor([1.0, 0.0, 0.0, 0.0], **factory)


class QuaternionDMP(_DiscretePrimitive):
    """Unit-quaternion DMP of an orientation, for any leading batch shape (Ude, Nemec, Petric & Morimoto,
    "Orientation in Cartesian space dynamic movement primitives", ICRA 2014, eqs. 16-20):

    `tau eta' = alpha_z (beta_z 2 log(g * conj(q)) - eta) + f(x) + C`, `tau q' = 1/2 eta * q`,
    `tau x' = -alpha_x x`, with the world-frame angular velocity `omega = eta / tau`, the forcing
    `f(x) = D sum_i psi_i(x) w_i / sum_i psi_i(x) * x`, `D = diag(2 log(g * conj(q0)))` (scaled per axis as
    the paper does, with the guarded rule of `_DiscretePrimitive` for axes whose span is small against the
    demonstration's range), the gains, canonical system and kernels of `DMP`, and `C [*batch, T, 3]` an
    additive coupling term. Quaternions are scalar-first `(w, x, y, z)`, as MuJoCo.

    API (fixed, other modules depend on it): `QuaternionDMP(n_basis, *, goal=[4], y0=[4], tau=1.0, ...)`;
    `QuaternionDMP.from_demonstration(demo [*batch, T, 4], dt, n_basis, ridge=...)` (demo signs made continuous
    first: `q` and `-q` are one orientation); `.rollout(n_steps, dt, *, goal=None, y0=None, tau=None,
    weights=None, coupling=None)` -> `OrientationTrajectory(quat [*batch, T, 4], omega [*batch, T, 3],
    omega_dot [*batch, T, 3])`; `.weights [*batch, 3, n_basis]`.

    Time discretisation: samples `t_k = k dt` from `q(0) = y0`, `omega(0) = omega0`. Over step
    `[t_k, t_k + dt)` the input `u_k = alpha_z beta_z (3/2 e_k - 1/2 e_{k-1}) + f_k + C_k` is held, with
    `e_k = 2 log(g * conj(q_k))` (extrapolated to the step's midpoint, Adams-Bashforth; `e_{-1} = e_0`) and
    `f_k` the forcing at the midpoint phase `x(t_k + dt / 2)` (as in `DMP`); the linear `eta` equation is
    integrated exactly, `eta_{k+1} = eta*_k + (eta_k - eta*_k) exp(-alpha_z dt / tau)` with
    `eta*_k = u_k / alpha_z`, and the orientation by the exponential map with the step's mean angular velocity,
    `q_{k+1} = exp(dt / 2 * omega_k) * q_k`, `omega_k = (1 / dt) int eta / tau dt` over the step, so every
    sample is a unit quaternion up to round-off. The state is carried as the error quaternion
    `g * conj(q_k)` (one product per step); `omega_dot[k]` is the system's angular acceleration at the sample,
    `(alpha_z (beta_z e_k - eta_k) + f(x(t_k)) + C_k) / tau^2`. The attractor being explicit, the scheme is
    stable only for `dt / tau` below ~0.24 (default gains; `_step_growth`, the spectral radius of the scheme
    linearised at the goal): beyond it a rollout warns, as its orientation diverges instead of converging.

    Parameters (`nn.Parameter`): `weights [*batch, 3, n_basis]`, `goal [*batch, 4]`, `y0 [*batch, 4]`; buffers:
    `omega0 [*batch, 3]` (initial angular velocity), `tau []`, `amplitude_scaled [*batch, 3]`, `goal_origin`.

    Flat parameters: `parameter_names` from `("weights", "goal")` (default `("weights",)`); the goal's block is
    the rotation vector `r [3]` of the goal in the tangent space at `goal_origin` (the goal at construction),
    `goal = exp(r / 2) * goal_origin`, so `get_parameters()` starts at `r = 0`, `set_parameters` round-trips
    for `|r| < pi` and no exploration of `r` ever leaves the unit sphere; `unflatten` gives
    `{"weights": [*batch, 3, n_basis], "goal": [*batch, 4]}`.
    Example (a rotation about z imitated; every sample is a unit quaternion)::

        >>> import math, torch
        >>> angle = torch.linspace(0, math.pi / 2, 101, dtype=torch.float64)
        >>> demo = torch.stack([torch.cos(angle / 2), 0 * angle, 0 * angle, torch.sin(angle / 2)], -1)  # [T, 4]
        >>> dmp = QuaternionDMP.from_demonstration(demo, dt=0.01, n_basis=30)
        >>> out = dmp.rollout(101, 0.01)
        >>> out.quat.shape, out.omega.shape
        (torch.Size([101, 4]), torch.Size([101, 3]))
        >>> bool((out.quat.norm(dim=-1) - 1).abs().max() < 1e-9)
        True
    """

    _parameter_choices = ("weights", "goal")

    def __init__(
        self,
        n_basis: int,
        *,
        weights=None,
        goal=None,
        y0=None,
        omega0=None,
        tau=1.0,
        alpha_z: float = 25.0,
        beta_z: float | None = None,
        alpha_x: float | None = None,
        amplitude_scaling: bool = True,
        dtype: torch.dtype | None = None,
        device=None,
    ):
        factory = _factory(dtype, device, weights, goal, y0, omega0)
        super().__init__(3, n_basis, tau=tau, alpha_z=alpha_z, beta_z=beta_z, alpha_x=alpha_x,
                         amplitude_scaling=amplitude_scaling, factory=factory)
        self.weights = nn.Parameter(self._check_param(weights, "weights", (3, self.n_basis), factory))
        self.goal = nn.Parameter(self._check_quat(goal, "goal", factory))
        self.y0 = nn.Parameter(self._check_quat(y0, "y0", factory))
        self.register_buffer("omega0", self._check_param(omega0, "omega0", (3,), factory))
        self.register_buffer("goal_origin", self.goal.detach().clone())
        self._scale_axes_of(2 * quat_log(quat_multiply(self.goal.detach(), quat_conjugate(self.y0.detach()))))

    def extra_repr(self) -> str:
        return (f"n_basis={self.n_basis}, batch_shape={tuple(self.batch_shape)}, tau={float(self._tau):.4g}, "
                f"alpha_z={self.alpha_z:g}, beta_z={self.beta_z:g}, alpha_x={self.alpha_x:g}, "
                f"amplitude_scaling={self.amplitude_scaling}")

    @property
    def batch_shape(self) -> torch.Size:
        """Broadcast batch shape of `weights`, `goal`, `y0`, `omega0` and `amplitude_scaled`."""
        return torch.broadcast_shapes(self.weights.shape[:-2], self.goal.shape[:-1], self.y0.shape[:-1],
                                      self.omega0.shape[:-1], self.amplitude_scaled.shape[:-1])

    @staticmethod
    def _check_quat(value, name: str, factory: dict) -> torch.Tensor:
        if value is None:
            return _identity(factory)
        return quat_normalise(torch.as_tensor(value).detach().to(**factory), name).clone()

    def _check_quat_override(self, value, name: str, own: torch.Tensor) -> torch.Tensor:
        """A unit-quaternion override, its sign that of the module's own value `own` (`q` and `-q` are one
        orientation, but `2 log(g * conj(q))` turns the short or the long way round depending on the sign)."""
        like = self._parameter_like()
        value = quat_normalise(torch.as_tensor(value, dtype=like.dtype, device=like.device), name)
        return torch.where((value * own.detach()).sum(-1, keepdim=True) < 0, -value, value)

    # flat parameters: weights as they are, the goal as a rotation vector at goal_origin
    def _block_shape(self, name: str) -> tuple:
        return (3, self.n_basis) if name == "weights" else (3,)

    def _read_block(self, name: str) -> torch.Tensor:
        if name == "weights":
            return self.weights
        return 2 * quat_log(quat_multiply(self.goal, quat_conjugate(self.goal_origin)))

    def _write_block(self, name: str, value: torch.Tensor) -> None:
        _copy_into(self.weights if name == "weights" else self.goal, self._block_overrides(name, value)[name])

    def _block_overrides(self, name: str, value: torch.Tensor) -> dict:
        if name == "weights":
            return {"weights": value}
        return {"goal": quat_multiply(quat_exp(value / 2), self.goal_origin)}

    # ------------------------------------------------------------------ rollout
    def rollout(self, n_steps: int, dt: float, *, goal=None, y0=None, tau=None, weights=None, coupling=None,
                omega0=None) -> OrientationTrajectory:
        """Roll the quaternion DMP out for `n_steps` samples `t_k = k dt`; overrides broadcast against the batch.

        Differentiable w.r.t. weights, goal, y0 and a `tau` tensor that requires grad (the time loop is
        sequential: the attractor `2 log(g * conj(q))` is nonlinear in `q`). A `goal` or `y0` override is taken
        with the sign of the module's own (`q` and `-q` are one orientation: a measured start may come with
        either sign, and the attractor would otherwise turn the long way round).

        Shapes: `goal, y0 [*batch, 4]`, `weights [*batch, 3, n_basis]`, `omega0 [*batch, 3]`,
        `coupling [*batch, T, 3]`, `tau []` -> `OrientationTrajectory` of `[*batch, T, 4 | 3]` tensors
        (time-major memory, as `DMP.rollout`).
        """
        n_steps, dt = self._check_steps(n_steps, dt)
        overrides = self._resolve(goal, y0, weights, omega0)
        tau = self._resolve_tau(tau)
        coupling = None if coupling is None else self._check_override(coupling, "coupling", (n_steps, 3))
        return self._integrate(self, n_steps, dt, tau, *overrides, coupling)

    def _resolve(self, goal, y0, weights, omega0, names=("goal", "y0")) -> tuple:
        """The rollout's `(weights, goal, y0, omega0)`: the module's own, or the checked overrides (errors name
        the goal and start by `names`)."""
        return (self.weights if weights is None else self._check_override(weights, "weights", (3, self.n_basis)),
                self.goal if goal is None else self._check_quat_override(goal, names[0], self.goal),
                self.y0 if y0 is None else self._check_quat_override(y0, names[1], self.y0),
                self.omega0 if omega0 is None else self._check_override(omega0, "omega0", (3,)))

    def _step_growth(self, h: float) -> float:
        """Spectral radius of one step of the class docstring's scheme at `dt / tau = h`, linearised at the goal
        (no forcing): the state `(e_k, e_{k-1}, eta_k)` of one axis maps to `(e_{k+1}, e_k, eta_{k+1})` with
        `eta*_k = beta_z (3/2 e_k - 1/2 e_{k-1})`, `eta_{k+1} = eta*_k + (eta_k - eta*_k) d`,
        `e_{k+1} = e_k - h (eta*_k + (eta_k - eta*_k) m)`, `d = exp(-alpha_z h)`, `m = (1 - d) / (alpha_z h)`."""
        decay = math.exp(-self.alpha_z * h)
        mean = (1 - decay) / (self.alpha_z * h)
        fixed = torch.tensor([1.5 * self.beta_z, -0.5 * self.beta_z, 0.0], dtype=torch.float64)
        eta = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        first = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        step = torch.stack([first - h * (fixed * (1 - mean) + eta * mean), first, fixed * (1 - decay) + eta * decay])
        return float(torch.linalg.eigvals(step).abs().max())

    def _integrate(self, canonical, n_steps, dt, tau, w, g, q0, omega0, coupling) -> OrientationTrajectory:
        """Step the discrete system of the class docstring, on the phase and kernels of `canonical` (this module,
        or the position DMP of a `PoseDMP`).

        At small batches a step costs its torch calls' dispatch, so a step is 20 calls: the error quaternion
        `g * conj(q_k)` is carried as its scalar and vector parts (no slicing), `quat_log`, `quat_exp` (with
        `sin |r| / |r| = sinc(|r| / pi)`) and the product with the step's exponential are written out on them, and
        `eta` is carried times `dt / (2 tau)`, so that the step's mean `eta` is the rotation `r_k = dt / 2 omega_k`
        (was 30 calls: the helpers on packed quaternions and a `quat_left_matrix` product). Where no gradient can
        flow, the loop runs in `torch.inference_mode` (no autograd bookkeeping per call); the outputs are ordinary
        tensors. Equal to the helpers' formulation to round-off (tests/test_quaternion_dmp.py keeps it as reference).
        """
        h = dt / float(tau.detach())
        if self._step_growth(h) > 1:
            warnings.warn(f"dt / tau = {h:.3g} is beyond the stability limit (~0.24 for alpha_z = 25) of the "
                          "orientation's integration: its rollout diverges instead of converging to the goal; "
                          "use a smaller dt", stacklevel=3)
        dtype = w.dtype
        tau = tau.to(dtype)
        span = 2 * quat_log(quat_multiply(g, quat_conjugate(q0)))  # 2 log(g * conj(q0)): [*batch, 3]
        effective = w * self.amplitude(span)[..., None]
        batch = torch.broadcast_shapes(effective.shape[:-2], g.shape[:-1], q0.shape[:-1], omega0.shape[:-1],
                                       () if coupling is None else coupling.shape[:-2])
        shape = (*batch, 3)
        times = canonical._sample_times(n_steps, dt, tau.dtype)
        features = torch.cat([canonical.forcing_features(n_steps, dt, tau),  # midpoints, for the steps
                              canonical._features_at(times, tau).to(dtype)])  # samples, for omega_dot
        forcing = features @ effective.expand(*shape, self.n_basis).reshape(-1, self.n_basis).T  # [2T, batch * 3]
        inputs, at_samples = forcing.view(2, n_steps, *shape).unbind(0)  # f_k, time-major [T, *batch, 3]
        if coupling is not None:
            coupling = coupling.expand(*batch, n_steps, 3).movedim(-2, 0)
            inputs, at_samples = inputs + coupling, at_samples + coupling
        decay = torch.exp(-self.alpha_z * dt / tau)  # exp(-alpha_z dt / tau)
        mean = (1 - decay) * tau / (self.alpha_z * dt)  # (1 / dt) int_0^dt exp(-alpha_z t / tau) dt
        # eta, eta* and the step's mean eta are carried times scale = dt / (2 tau): the mean is then the step's
        # rotation r_k = dt / 2 omega_k itself, and e_k / 2 enters eta* with the gain beta_z dt / tau
        scale = dt / (2 * tau)
        held = (inputs * (scale / self.alpha_z)).unbind(0)  # scale * (f_k + C_k) / alpha_z, one view per step
        gain = 2 * self.beta_z * scale
        extrapolate = torch.tensor(1.5, dtype=dtype, device=w.device)  # e(t_k + dt / 2) = lerp(e_{k-1}, e_k, 3/2)
        inv_pi = torch.tensor(1 / math.pi, dtype=dtype, device=w.device)
        tiny = torch.finfo(dtype).tiny
        # the error quaternion g * conj(q_k) as its scalar [*batch, 1] and vector [*batch, 3] parts
        ew, ev = quat_multiply(g, quat_conjugate(q0)).expand(*batch, 4).split((1, 3), -1)
        eta = (omega0 * (dt / 2)).expand(shape)  # scale * eta_0 = scale * tau omega0
        ews, evs, etas, logs = [], [], [], []  # logs: log(g * conj(q_k)) = e_k / 2
        norm, clamp, atan2, div, mul, lerp, addcmul, cos, sinc, dot, cross = (
            torch.linalg.vector_norm, torch.clamp_min, torch.atan2, torch.div, torch.mul, torch.lerp, torch.addcmul,
            torch.cos, torch.sinc, torch.sum, torch.linalg.cross)
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in (inputs, tau, g, q0, omega0))
        with torch.inference_mode(not grad):
            for k in range(n_steps):
                ews.append(ew)
                evs.append(ev)
                etas.append(eta)
                n = clamp(norm(ev, 2, -1, True), tiny)  # |v|, off zero (finite values and gradients at the goal)
                log = mul(div(atan2(n, ew), n), ev)  # quat_log: atan2(|v|, w) v / |v|
                fixed = addcmul(held[k], lerp(logs[-1], log, extrapolate) if k else log, gain)  # scale * eta*_k
                logs.append(log)
                rotation = lerp(fixed, eta, mean)  # r_k = scale * (eta*_k + (eta_k - eta*_k) mean)
                eta = lerp(fixed, eta, decay)  # scale * eta_{k+1}
                angle = norm(rotation, 2, -1, True)
                cosine, axis = cos(angle), mul(sinc(mul(angle, inv_pi)), rotation)  # exp(-r_k) = (cosine, -axis)
                # g conj(q_{k+1}) = g conj(q_k) * exp(-r_k): the Hamilton product with (cosine, -axis), written out
                ew, ev = (addcmul(dot(mul(ev, axis), -1, True), cosine, ew),
                          addcmul(addcmul(cross(axis, ev), cosine, ev), ew, axis, value=-1))
        ew, ev, logs = torch.stack(ews), torch.stack(evs), torch.stack(logs)  # time-major [T, *batch, 1 | 3 | 3]
        etas = torch.stack(etas)
        # q_k = conj(g conj(q_k)) * g is linear in the error: its component j times conj(e_j) * g, summed over j
        rows = quat_multiply(quat_conjugate(torch.eye(4, dtype=dtype, device=w.device)), g[..., None, :])
        quat = addcmul(addcmul(addcmul(ew * rows[..., 0, :], ev[..., :1], rows[..., 1, :]), ev[..., 1:2],
                               rows[..., 2, :]), ev[..., 2:], rows[..., 3, :])
        quat = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
        # omega = eta / tau = etas / (scale tau); omega_dot = (alpha_z (beta_z e_k - eta_k) + f(x(t_k)) + C_k) / tau^2
        omega = etas * (2 / dt)
        omega_dot = addcmul(addcmul(at_samples / tau**2, logs, 2 * self.alpha_z * self.beta_z / tau**2), etas,
                            -2 * self.alpha_z / (dt * tau))
        return OrientationTrajectory(quat.movedim(0, -2), omega.movedim(0, -2), omega_dot.movedim(0, -2))

    # ------------------------------------------------------------------ imitation
    @classmethod
    def from_demonstration(cls, demo, dt: float, n_basis: int, ridge: float = 1e-8, *, tau=None,
                           **kwargs) -> "QuaternionDMP":
        """Fit a quaternion DMP to one or many orientation demonstrations with one batched ridge solve.

        The demonstration's signs are made continuous first (`quat_continuous`: `q` and `-q` are one
        orientation), then `g = q_{T-1}`, `y0 = q_0`, `tau = (T - 1) dt` unless given, the angular velocity
        `omega_k = 2 q'_k * conj(q_k)` and acceleration `omega'_k` by second-order finite differences, and
        the forcing target `f_target(t_k) = tau^2 omega'_k - alpha_z (beta_z 2 log(g * conj(q_k)) - tau omega_k)`
        (Ude et al. 2014, eq. 21) is fitted exactly as `DMP.from_demonstration` fits its own (the same code:
        per-axis amplitude rule, one Cholesky solve for all demonstrations and axes).

        Shapes: `demo [*batch, T, 4]` (or a sequence of `[T, 4]`) -> weights `[*batch, 3, n_basis]`.
        Extra keyword arguments go to the constructor.
        """
        demo = quat_continuous(quat_normalise(check_demonstration(demo, "demo", n_dofs=4), "demo"))
        n_steps, dt = cls._check_steps(demo.shape[-2], dt)
        tau = (n_steps - 1) * dt if tau is None else tau
        dmp = cls(n_basis, goal=demo[..., -1, :], y0=demo[..., 0, :], tau=tau, dtype=demo.dtype,
                  device=demo.device, **kwargs)
        dmp._imitate(demo, dt, ridge)
        return dmp

    def _imitate(self, demo: torch.Tensor, dt: float, ridge: float) -> None:
        """Set `omega0` and the weights from sign-continuous demonstrations `demo [*batch, T, 4]`."""
        omega = 2 * quat_multiply(finite_difference(demo, dt), quat_conjugate(demo))[..., 1:]
        error = 2 * quat_log(quat_multiply(self.goal.detach()[..., None, :], quat_conjugate(demo)))
        target = self._forcing_target(error, omega, finite_difference(omega, dt), self.tau.to(demo.dtype))
        work = _work_dtype(demo.device, demo.dtype)
        features = self._features_at(self._sample_times(demo.shape[-2], dt, work), self.tau.to(work))
        self.omega0 = omega[..., 0, :].clone()
        low, high = torch.aminmax(error, dim=-2)
        self._fit_forcing(features.T.to(demo.dtype) @ target, features, error[..., 0, :], high - low, ridge)

