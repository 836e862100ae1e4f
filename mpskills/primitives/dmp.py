"""Discrete dynamic movement primitives (Ijspeert/Schaal) as a batched, differentiable torch module."""

from __future__ import annotations

import warnings
from collections import OrderedDict
from typing import NamedTuple

import torch
from torch import nn

from .basis import gaussian_centres, normalised_gaussians
from .imitation import check_demonstration, check_derivative, finite_difference, ridge_solve
from .parameters import FlatParameters, _copy_into


class Trajectory(NamedTuple):
    """Positions, velocities and accelerations of a rollout, each `[*batch, T, n_dofs]`."""

    pos: torch.Tensor
    vel: torch.Tensor
    acc: torch.Tensor


def _work_dtype(device: torch.device, dtype: torch.dtype) -> torch.dtype:
    """Precision for building discretisations and bases: float64 wherever the device has it."""
    return dtype if device.type == "mps" else torch.float64


def transformation_matrix(alpha_z: float, beta_z: float, *, dtype=None, device=None) -> torch.Tensor:
    """System matrix `A` of the transformation system in the state `s = (y, z)`.

    `tau z' = alpha_z (beta_z (g - y) - z) + u`, `tau y' = z`  <=>  `tau s' = A s + b u'`, with
    `A = [[0, 1], [-alpha_z beta_z, -alpha_z]]`, `b = (0, 1)` and the input `u' = alpha_z beta_z g + f + C`.

    Returns `[2, 2]`.
    """
    return torch.tensor([[0.0, 1.0], [-alpha_z * beta_z, -alpha_z]], dtype=dtype, device=device)


def zero_order_hold(A: torch.Tensor, dt_over_tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact discretisation of `tau s' = A s + b u` for an input `u` held constant over one step.

    `s_{k+1} = Phi s_k + Gamma u_k` with `Phi = exp(A dt / tau)`, `Gamma = int_0^dt exp(A r / tau) dr b / tau`,
    both read off one matrix exponential of the augmented system `exp([[A, b], [0, 0]] dt / tau)`.

    Shapes: `A [2, 2]`, `dt_over_tau []` -> `(Phi [2, 2], Gamma [2])`.
    """
    b = torch.tensor([[0.0], [1.0]], dtype=A.dtype, device=A.device)
    augmented = torch.cat([torch.cat([A, b], dim=1), torch.zeros(1, 3, dtype=A.dtype, device=A.device)])
    expm = torch.linalg.matrix_exp(augmented * dt_over_tau)
    return expm[:2, :2], expm[:2, 2]


def _kinematics(A: torch.Tensor, tau: torch.Tensor, y: torch.Tensor, z: torch.Tensor, u: torch.Tensor) -> tuple:
    """Position, velocity and acceleration of the transformation system in the state `(y, z)` with input `u`:
    `(y, z / tau, (alpha_z (beta_z (g - y) - z) + f + C) / tau^2)`, the last written `(A[1] . (y, z) + u) / tau^2`."""
    return y, z / tau, (A[1, 0] * y + A[1, 1] * z + u) / tau**2


def _check_shape(value: torch.Tensor, name: str, trailing: tuple) -> torch.Tensor:
    """Raise a ValueError naming `name` unless `value` is `[*batch, *trailing]`."""
    if value.dim() < len(trailing) or tuple(value.shape[value.dim() - len(trailing):]) != trailing:
        raise ValueError(f"{name}: expected shape [*batch, {', '.join(map(str, trailing))}], got {tuple(value.shape)}")
    return value


_BLOCK = 64  # steps unrolled per matrix product when stepping with a coupling term
# the chunked basis rollout (DMP._rollout_basis; the figures measured there)
_CHUNK = 100  # steps per chunk
_CHUNK_COLUMNS = 8192  # columns (episodes x DoFs) per matrix product: their operand stays in cache
_CHUNKED_MIN_COLUMNS = 128  # fewest columns (batch x n_dofs) that go chunk by chunk
_CHUNKED_MAX_WIDTH = 0.6  # most columns of a chunk's basis, as a fraction of the trajectory basis', that go chunked


def _block_transition(A: torch.Tensor, dt_over_tau: torch.Tensor, n: int) -> torch.Tensor:
    """`n` zero-order-hold steps `s_{k+1} = Phi s_k + Gamma u_k` unrolled into one linear map.

    `s_{k+j} = Phi^j s_k + sum_{i<j} Phi^{j-1-i} Gamma u_{k+i}` for `j = 0 .. n`, written
    `[s_{k+j}]_c = M[c, j] . (y_k, z_k, u_k, .., u_{k+n-1})`. Row `j` uses only the first `j` inputs, so
    `M[:, :m + 1, :m + 2]` is the map of a block of `m < n` steps.

    Returns `M [2, n + 1, n + 2]`.
    """
    phi, gamma = zero_order_hold(A, dt_over_tau)
    powers = [torch.eye(2, dtype=A.dtype, device=A.device)]
    for _ in range(n):
        powers.append(phi @ powers[-1])
    powers = torch.stack(powers)  # Phi^j: [n + 1, 2, 2]
    impulse = powers[:-1] @ gamma  # Phi^m Gamma, m = 0 .. n-1
    lag = torch.arange(n + 1, device=A.device)[:, None] - torch.arange(n, device=A.device)  # j - i
    response = torch.where((lag >= 1)[..., None], impulse[(lag - 1).clamp(0, n - 1)], torch.zeros_like(gamma))
    return torch.cat([powers.permute(1, 0, 2), response.permute(2, 0, 1)], dim=-1)



def _check_count(value, name: str) -> int:
    """A positive integer (`3` or `3.0`, not `2.5`), else a ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value or value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


def _factory(dtype, device, *values) -> dict:
    """dtype and device of a new module: the given ones, else those of the first tensor among `values`."""
    given = next((v for v in values if isinstance(v, torch.Tensor)), None)
    dtype = dtype or (given.dtype if given is not None and given.is_floating_point() else torch.get_default_dtype())
    device = torch.device(device) if device is not None else (given.device if given is not None else None)
    return dict(dtype=dtype, device=device)


class _DiscretePrimitive(FlatParameters, nn.Module):
    """What the discrete primitives (`DMP`, `QuaternionDMP`) share: the gains `alpha_z, beta_z`, the canonical
    system `tau x' = -alpha_x x` and its kernels, the temporal scale `tau`, the checks of their inputs, the
    forcing features, the amplitude rule and the ridge fit of the forcing weights.

    Amplitude scaling multiplies the forcing of axis `i` by its span `s_i` (`g - y0` for a DMP,
    `2 log(g * conj(q0))` for a quaternion DMP). An imitated primitive scales only the axes whose span is at
    least `min_relative_amplitude` (0.1) times the demonstration's range along that axis (max - min over time,
    `DMP` reads it off ~64 samples):
    dividing the forcing target by a span much smaller than the movement itself (a loop, a stroke that
    returns) gives huge weights that a new goal then multiplies into a huge movement. The other axes are
    left unscaled (factor 1, with one warning), so such a demonstration generalises to a new goal by its
    attractor alone. The choice is the boolean buffer `amplitude_scaled [*batch, n_axes]`, made when the
    primitive gets its goal and start: imitation decides by the rule above, the constructor scales the axes
    whose span between the given (or default) goal and start exceeds `min_amplitude` (1e-8), so that a
    primitive made with `goal == y0` (the defaults) drives its forcing by its weights alone. A scaled axis
    multiplies its forcing by the span of each rollout, overrides included, continuously down to zero: a goal
    at the start gives no forcing (the movement stays at its start), as the transformation system prescribes.
    """

    min_amplitude = 1e-8
    min_relative_amplitude = 0.1

    def __init__(self, n_axes: int, n_basis: int, *, tau, alpha_z, beta_z, alpha_x, amplitude_scaling, factory):
        super().__init__()
        self.n_basis = _check_count(n_basis, "n_basis")
        self.alpha_z = float(alpha_z)
        self.beta_z = float(beta_z) if beta_z is not None else self.alpha_z / 4
        self.alpha_x = float(alpha_x) if alpha_x is not None else self.alpha_z / 3
        self.amplitude_scaling = bool(amplitude_scaling)
        centres, widths = self._kernel_parameters(factory)
        self.register_buffer("centres", centres, persistent=False)
        self.register_buffer("widths", widths, persistent=False)
        self.register_buffer("_tau", self._check_tau(tau, factory).detach())
        self.register_buffer("amplitude_scaled", torch.full((n_axes,), self.amplitude_scaling, device=factory["device"]))

    # ------------------------------------------------------------------ parameters and checks
    @property
    def tau(self) -> torch.Tensor:
        """Temporal scale `tau` (a 0-dim tensor); assign a positive number or 0-dim tensor to change it."""
        return self._tau

    @tau.setter
    def tau(self, value) -> None:
        self._tau = self._check_tau(value, dict(dtype=self._tau.dtype, device=self._tau.device)).detach()

    @staticmethod
    def _check_param(value, name: str, trailing: tuple, factory: dict) -> torch.Tensor:
        if value is None:
            return torch.zeros(trailing, **factory)
        value = _check_shape(torch.as_tensor(value).detach().to(**factory), name, trailing)
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
        return value.clone()

    @staticmethod
    def _check_tau(tau, factory: dict) -> torch.Tensor:
        tau = torch.as_tensor(tau, **factory)
        if tau.dim() != 0 or not bool(tau > 0) or not bool(torch.isfinite(tau)):
            raise ValueError(f"tau: expected a positive finite scalar, got {tau!r}")
        return tau

    def _check_override(self, value, name: str, trailing: tuple) -> torch.Tensor:
        like = self._parameter_like()
        value = _check_shape(torch.as_tensor(value, dtype=like.dtype, device=like.device), name, trailing)
        if not bool(torch.isfinite(value.detach()).all()):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
        return value

    @staticmethod
    def _check_steps(n_steps, dt) -> tuple[int, float]:
        n_steps = _check_count(n_steps, "n_steps")
        try:
            step = float(dt)
        except (TypeError, ValueError, RuntimeError):  # e.g. the sample times of a demonstration
            got = f"a {type(dt).__name__} of shape {tuple(dt.shape)}" if hasattr(dt, "shape") else repr(dt)
            raise ValueError(f"dt: expected one positive finite time step (samples are uniformly spaced), got {got}"
                             ) from None
        if not 0 < step < float("inf"):
            raise ValueError(f"dt: expected a positive finite time step, got {dt!r}")
        return n_steps, step

    # ------------------------------------------------------------------ canonical system and forcing term
    def phase(self, t: torch.Tensor, tau=None) -> torch.Tensor:
        """Canonical system `tau x' = -alpha_x x`, `x(0) = 1`, solved exactly: `x(t) = exp(-alpha_x t / tau)`."""
        tau = self._tau if tau is None else tau
        return torch.exp(-self.alpha_x * t / tau)

    def _kernel_parameters(self, factory: dict) -> tuple[torch.Tensor, torch.Tensor]:
        return gaussian_centres(self.n_basis, self.alpha_x, **factory)

    def _features_at(self, t: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """`psi(x(t)) / sum psi(x(t)) * x(t)` at the times `t [T]` -> `[T, n_basis]`."""
        x = self.phase(t, tau)
        return normalised_gaussians(x, self.centres.to(x.dtype), self.widths.to(x.dtype)) * x[..., None]

    def forcing_features(self, n_steps: int, dt: float, tau=None) -> torch.Tensor:
        """Features multiplying the weights in the forcing term of each rollout step (before amplitude scaling).

        `phi_k = psi(x_k) / sum_i psi_i(x_k) * x_k` at the step's midpoint phase `x_k = x(t_k + dt / 2)`, so that
        the forcing of step k is `f_k = phi_k^T w * s` (`s` the amplitude factor): a rollout with weights `w + dw`
        equals one with weights `w` and coupling `C_k = phi_k^T dw * s`.

        Returns `[T, n_basis]` in the parameters' dtype and device.
        """
        n_steps, dt = self._check_steps(n_steps, dt)
        tau = self._resolve_tau(tau)
        t = self._sample_times(n_steps, dt, tau.dtype) + dt / 2
        return self._features_at(t, tau).to(self._parameter_like().dtype)

    def amplitude(self, span: torch.Tensor) -> torch.Tensor:
        """Amplitude factor of the forcing term per axis: the span `s` where `amplitude_scaled`, else 1.
        Shapes: `span [*batch, n_axes]` -> `[*batch, n_axes]`."""
        return torch.where(self.amplitude_scaled, span, torch.ones_like(span))

    def _scale_axes_of(self, span: torch.Tensor) -> None:
        """`amplitude_scaled` of a primitive made with the span `span [*batch, n_axes]` between its goal and
        start: the axes whose span exceeds `min_amplitude`, if `amplitude_scaling`."""
        self.amplitude_scaled = (span.abs() > self.min_amplitude) & self.amplitude_scaling

    def _resolve_tau(self, tau) -> torch.Tensor:
        if tau is None:
            tau = self._tau
        elif not isinstance(tau, torch.Tensor) or not tau.requires_grad:
            tau = self._check_tau(tau, dict(dtype=self._tau.dtype, device=self._tau.device))
        elif tau.dim() != 0 or not bool(tau.detach() > 0):
            raise ValueError(f"tau: expected a positive finite scalar, got {tau!r}")
        return tau.to(_work_dtype(self._tau.device, self._tau.dtype))

    def _sample_times(self, n_steps: int, dt: float, dtype) -> torch.Tensor:
        return torch.arange(n_steps, dtype=dtype, device=self._tau.device) * dt

    # ------------------------------------------------------------------ imitation
    def _forcing_target(self, error: torch.Tensor, vel: torch.Tensor, acc: torch.Tensor, tau) -> torch.Tensor:
        """The transformation system solved for the forcing along a demonstration,
        `f_target = tau^2 acc - alpha_z (beta_z error - tau vel)` (`error = g - y`, or `2 log(g * conj(q))`)."""
        return tau**2 * acc - self.alpha_z * (self.beta_z * error - tau * vel)

    def _fit_forcing(self, projected: torch.Tensor, features: torch.Tensor, span: torch.Tensor,
                     extent: torch.Tensor, ridge: float) -> None:
        """Set the weights to the ridge least-squares fit of the forcing target along the demonstrations.

        `projected = X^T f_target [*batch, n_basis, n_axes]`, the forcing target projected on the features
        `X [T, n_basis]` at the sample times; it is divided by the amplitude factor (decided here from the
        span and the demonstrations' extent `[*batch, n_axes]`, see the class docstring) and solved with one
        Cholesky factorisation of `X^T X + ridge I` for all demonstrations and axes.
        """
        if self.amplitude_scaling:
            scaled = (span.abs() >= self.min_relative_amplitude * extent) & (span.abs() > self.min_amplitude)
            moving = extent > self.min_amplitude  # an axis that never moves has no forcing to scale: no warning
            if not bool((scaled | ~moving).all()):
                warnings.warn(
                    f"{int((~scaled & moving).sum())} of {scaled.numel()} demonstrated axes move but have a span "
                    f"|goal - start| below {self.min_relative_amplitude} x their range (or {self.min_amplitude}): "
                    "their forcing is not amplitude-scaled",
                    stacklevel=4)
            self.amplitude_scaled = scaled
        projected = projected / self.amplitude(span)[..., None, :]
        self.weights = nn.Parameter(ridge_solve(features, projected, ridge).transpose(-1, -2).contiguous())


class DMP(_DiscretePrimitive):
    """Discrete dynamic movement primitive for `n_dofs` DoFs and any leading batch shape.

    Per DoF (Ijspeert, Nakanishi & Schaal; Peters & Schaal, ICONIP 2007, Sect. 2.1):
    `tau z' = alpha_z (beta_z (g - y) - z) + f(x) + C`, `tau y' = z`, `tau x' = -alpha_x x`,
    `f(x) = sum_i psi_i(x) w_i / sum_i psi_i(x) * x * (g - y0)`, `psi_i(x) = exp(-h_i (x - c_i)^2)`,
    with `alpha_z = 25`, `beta_z = alpha_z / 4` (critical damping), `alpha_x = alpha_z / 3` by default and the
    kernels of `gaussian_centres`. `C` is an additive coupling term (feedback, obstacle avoidance, per-step
    exploration noise).

    Time discretisation (both rollout paths, exactly the same discrete system): samples `t_k = k dt`,
    `k = 0 .. T-1`, starting from `y(0) = y0`, `y'(0) = yd0`. Over step `[t_k, t_k + dt)` the input
    `alpha_z beta_z g + f_k + C_k` is held constant, `f_k` being the forcing at the interval midpoint
    `x(t_k + dt / 2)` (midpoint rule: the discrete rollout is second-order accurate in `dt` for the
    continuous ODE), and the 2x2 linear system is integrated exactly (`zero_order_hold`). `vel[k] = z_k / tau`
    and `acc[k] = (alpha_z (beta_z (g - y_k) - z_k) + f_k + C_k) / tau^2` is the acceleration at the start of
    step k. Without coupling, the rollout is affine in `(w (g - y0), g, y0, yd0)`, so it is a matrix product
    with a cached trajectory basis (`method="basis"`, chunk by chunk in time for large batches, see
    `_rollout_basis`); otherwise it steps the same discrete system
    (`method="zoh"`: `_block_transition`, 64 steps unrolled into one matrix product at a time, the state
    carried from block to block).

    Amplitude scaling (`amplitude_scaling=True`, the default) multiplies the forcing by `g - y0`, per DoF, with
    the imitation rule of `_DiscretePrimitive` for demonstrations whose goal lies close to their start (and
    not on the DoFs a DMP is made with `goal == y0`, e.g. the default zeros).

    Parameters (`nn.Parameter`): `weights [*batch, n_dofs, n_basis]`, `goal [*batch, n_dofs]`,
    `y0 [*batch, n_dofs]`; buffers: `yd0 [*batch, n_dofs]` (initial velocity), `tau []` (temporal scale, the
    movement's duration for an imitated DMP), `amplitude_scaled [*batch, n_dofs]`. Their batch shapes broadcast.

    Flat parameters (`FlatParameters`): `parameter_names` from `("weights", "goal")` (default `("weights",)`),
    `theta = (weights row-major [n_dofs * n_basis], goal [n_dofs])`; `unflatten(theta [*batch, P])` gives
    `{"weights": [*batch, n_dofs, n_basis], "goal": [*batch, n_dofs]}` for `rollout`.
    Example (imitate a reach, then roll it out to two new goals at once)::

        >>> import torch
        >>> s = torch.linspace(0, 1, 101, dtype=torch.float64)[:, None]
        >>> demo = 0.5 * (10 * s**3 - 15 * s**4 + 6 * s**5)            # [T, 1], 1 s at dt = 0.01
        >>> dmp = DMP.from_demonstration(demo, dt=0.01, n_basis=20)
        >>> bool((dmp.rollout(101, 0.01).pos - demo).abs().max() < 1e-3)
        True
        >>> dmp.rollout(101, 0.01, goal=torch.tensor([[0.8], [0.2]], dtype=torch.float64)).pos.shape
        torch.Size([2, 101, 1])
    """

    _parameter_choices = ("weights", "goal")

    def __init__(
        self,
        n_dofs: int,
        n_basis: int,
        *,
        weights=None,
        goal=None,
        y0=None,
        yd0=None,
        tau=1.0,
        alpha_z: float = 25.0,
        beta_z: float | None = None,
        alpha_x: float | None = None,
        amplitude_scaling: bool = True,
        dtype: torch.dtype | None = None,
        device=None,
    ):
        self.n_dofs = _check_count(n_dofs, "n_dofs")
        factory = _factory(dtype, device, weights, goal, y0, yd0)
        super().__init__(self.n_dofs, n_basis, tau=tau, alpha_z=alpha_z, beta_z=beta_z, alpha_x=alpha_x,
                         amplitude_scaling=amplitude_scaling, factory=factory)
        self.weights = nn.Parameter(self._check_param(weights, "weights", (self.n_dofs, self.n_basis), factory))
        self.goal = nn.Parameter(self._check_param(goal, "goal", (self.n_dofs,), factory))
        self.y0 = nn.Parameter(self._check_param(y0, "y0", (self.n_dofs,), factory))
        self.register_buffer("yd0", self._check_param(yd0, "yd0", (self.n_dofs,), factory))
        self._scale_axes_of(self.goal.detach() - self.y0.detach())
        self._basis_cache: OrderedDict = OrderedDict()

    def extra_repr(self) -> str:
        return (f"n_dofs={self.n_dofs}, n_basis={self.n_basis}, batch_shape={tuple(self.batch_shape)}, "
                f"tau={float(self._tau):.4g}, alpha_z={self.alpha_z:g}, beta_z={self.beta_z:g}, "
                f"alpha_x={self.alpha_x:g}, amplitude_scaling={self.amplitude_scaling}")

    @property
    def batch_shape(self) -> torch.Size:
        """Broadcast batch shape of `weights`, `goal`, `y0`, `yd0` and `amplitude_scaled`."""
        return torch.broadcast_shapes(self.weights.shape[:-2], self.goal.shape[:-1], self.y0.shape[:-1],
                                      self.yd0.shape[:-1], self.amplitude_scaled.shape[:-1])

    # flat parameters: the blocks of theta are the module's own parameters
    def _block_shape(self, name: str) -> tuple:
        return (self.n_dofs, self.n_basis) if name == "weights" else (self.n_dofs,)

    def _read_block(self, name: str) -> torch.Tensor:
        return getattr(self, name)

    def _write_block(self, name: str, value: torch.Tensor) -> None:
        _copy_into(getattr(self, name), value)

    def _block_overrides(self, name: str, value: torch.Tensor) -> dict:
        return {name: value}

    def _basis_settings(self) -> tuple:
        """Constants the trajectory basis depends on besides (n_steps, dt, tau): part of its cache key, the
        kernels' values included (assigning `dmp.widths` or changing it in place rebuilds the basis)."""
        return (self.alpha_z, self.beta_z, self.alpha_x, tuple(self.centres.tolist()), tuple(self.widths.tolist()))

    # ------------------------------------------------------------------ rollout
    def trajectory_basis(self, n_steps: int, dt: float, tau=None) -> torch.Tensor:
        """Trajectory basis `Q`: every rollout without coupling is `Q @ (w (g - y0), g, y0, yd0)` per DoF.

        Solves the discrete system of the class docstring in closed form: with `Phi_k = exp(A t_k / tau)` and
        the impulse response `G_k = Phi_{k-1} Gamma` (`G_0 = 0`), the state is
        `s_k = Phi_k s_0 + sum_{j<k} G_{k-j} u_j`, a causal convolution evaluated by FFT; the input columns
        `u_j` are the forcing features of step j and the goal input `alpha_z beta_z`. Cached per
        `(n_steps, dt, tau, dtype, device)` and the system's constants unless `tau` requires grad, in which case it is rebuilt with autograd.

        Returns `[3, T, n_basis + 3]`: (pos, vel, acc) x time x (forcing features, goal, y0, yd0).
        """
        n_steps, dt = self._check_steps(n_steps, dt)
        tau = self._resolve_tau(tau)
        if tau.requires_grad:
            return self._build_basis(n_steps, dt, tau).to(self.weights.dtype)
        return self._cached_bases(n_steps, dt, tau)["basis"]

    def _cached_bases(self, n_steps: int, dt: float, tau: torch.Tensor) -> dict:
        """The cache entry of `(n_steps, dt, tau)`: `{"basis": trajectory basis}`, plus `"chunks"` (`_Chunks`)
        once a chunked rollout has used it."""
        key = (n_steps, dt, float(tau), self.weights.dtype, self.weights.device, self._basis_settings())
        if key in self._basis_cache:
            self._basis_cache.move_to_end(key)
            return self._basis_cache[key]
        with torch.inference_mode(False), torch.no_grad():  # a cached basis must serve autograd later on too
            entry = self._basis_cache[key] = {"basis": self._build_basis(n_steps, dt, tau).to(self.weights.dtype)}
        if len(self._basis_cache) > 8:
            self._basis_cache.popitem(last=False)
        return entry

    def _chunked_basis(self, n_steps: int, dt: float, tau: torch.Tensor) -> "_Chunks":
        """The chunked form of `trajectory_basis(n_steps, dt, tau)` (see `_rollout_basis`), cached with it."""
        entry = self._cached_bases(n_steps, dt, tau)
        if "chunks" not in entry:
            with torch.inference_mode(False), torch.no_grad():
                entry["chunks"] = self._build_chunks(entry["basis"], n_steps, dt, tau)
        return entry["chunks"]

    def _build_chunks(self, basis: torch.Tensor, n_steps: int, dt: float, tau: torch.Tensor) -> "_Chunks":
        """Chunks of `_CHUNK` steps from `t_s = s dt`, `s = 0, _CHUNK, ..`: each one's start rows, its window of
        forcing features (the smallest cyclic range of `width` features holding those active in any chunk: a
        feature is active where its value exceeds `eps(dtype)` times its peak over the rollout) and its basis,
        the trajectory basis of `_CHUNK` steps from `t_s` restricted to (window, goal, y0, yd0)."""
        n, length, device = self.n_basis, _CHUNK, tau.device
        first = torch.arange(0, n_steps, length, device=device)  # the chunks' first steps s: [C]
        n_chunks = first.numel()
        features = self._features_at(self._sample_times(n_steps, dt, tau.dtype) + dt / 2, tau)  # [T, n_basis]
        active = features > torch.finfo(basis.dtype).eps * features.amax(0)
        active = torch.cat([active, active.new_zeros(n_chunks * length - n_steps, n)])
        active = active.view(n_chunks, length, n).any(1)  # [C, n_basis]
        lag = (torch.arange(n, device=device) - torch.arange(n, device=device)[:, None]) % n  # [a, i]: (i - a) mod n
        reach = torch.where(active[:, None, :], lag + 1, 0).amax(-1)  # [C, a]: window from a holding the active ones
        width = int(reach.amin(-1).max())
        window = (reach.argmin(-1)[:, None] + torch.arange(width, device=device)) % n  # [C, W]
        local = self._build_basis(length, dt, tau, first.to(tau.dtype) * dt)  # [C, 3, L, P]
        own = torch.cat([window, torch.arange(n, n + 3, device=device).expand(n_chunks, 3)], dim=1)
        blocks = local.gather(-1, own[:, None, None, :].expand(n_chunks, 3, length, width + 3))
        state = n + 3 + 2 * torch.arange(n_chunks, device=device)[:, None] + torch.arange(2, device=device)
        columns = torch.cat([own[:, :-2], state], dim=1)  # [C, W + 3] of (coefficients, start states)
        starts = basis[:2, first].transpose(0, 1).reshape(2 * n_chunks, n + 3)  # rows of (y, y') at t_s
        return _Chunks(length, starts, columns, blocks.to(basis.dtype))

    def _build_basis(self, n_steps: int, dt: float, tau: torch.Tensor, start=0.0) -> torch.Tensor:
        """`trajectory_basis` of rollouts of `n_steps` steps that begin at the times `start [*C]` (`0`: the
        trajectory basis itself): their phase starts at `x(start)`, their state at the coefficients `(y0, yd0)`.

        Returns `[*C, 3, T, n_basis + 3]` in `tau`'s dtype.
        """
        A = transformation_matrix(self.alpha_z, self.beta_z, dtype=tau.dtype, device=tau.device)
        t = self._sample_times(n_steps, dt, tau.dtype)
        phis = torch.linalg.matrix_exp(A * (t / tau)[:, None, None])  # Phi_k = exp(A t_k / tau): [T, 2, 2]
        _, gamma = zero_order_hold(A, dt / tau)
        impulse = torch.cat([torch.zeros(1, 2, dtype=tau.dtype, device=tau.device), phis[:-1] @ gamma])  # G_k
        start = torch.as_tensor(start, dtype=tau.dtype, device=tau.device)[..., None]  # [*C, 1]
        features = self._features_at(start + t + dt / 2, tau)  # [*C, T, n_basis]
        goal_input = torch.full_like(features[..., :1], self.alpha_z * self.beta_z)
        inputs = torch.cat([features, goal_input], dim=-1)  # u_j: [*C, T, n_basis + 1]
        n_fft = 2 * n_steps
        forced = torch.fft.irfft(
            torch.fft.rfft(impulse, n_fft, dim=0)[:, :, None] * torch.fft.rfft(inputs, n_fft, dim=-2)[..., None, :],
            n_fft,
            dim=-3,
        )[..., :n_steps, :, :]  # sum_{j<k} G_{k-j} u_j: [*C, T, 2, n_basis + 1]
        free = torch.stack([phis[:, :, 0], tau * phis[:, :, 1]], dim=-1)  # s_0 = (y0, tau yd0): [T, 2, 2]
        states = torch.cat([forced, free.expand(*forced.shape[:-1], 2)], dim=-1)  # [*C, T, 2, P]
        inputs = torch.cat([inputs, torch.zeros_like(inputs[..., :2])], dim=-1)
        return torch.stack(_kinematics(A, tau, states[..., 0, :], states[..., 1, :], inputs), dim=-3)

    def rollout(
        self,
        n_steps: int,
        dt: float,
        goal=None,
        y0=None,
        tau=None,
        weights=None,
        coupling=None,
        yd0=None,
        *,
        method: str | None = None,
    ) -> Trajectory:
        """Roll the DMP out for `n_steps` samples `t_k = k dt`; overrides broadcast against the batch.

        `method="basis"`: the matrix product with `trajectory_basis` (no coupling allowed; chunk by chunk in
        time for large batches, equal to the one product to the dtype's rounding, see `_rollout_basis`);
        `method="zoh"`: exact zero-order-hold stepping of the same discrete system, with the coupling
        `C [*batch, T, n_dofs]` (an additive acceleration-level input of the transformation system, held over
        each step; zero if not given). The default picks `"basis"` without coupling and `"zoh"` with it. Both
        are differentiable w.r.t. weights, goal, y0 and a `tau` tensor that requires grad.

        Shapes: `goal, y0, yd0 [*batch, n_dofs]`, `weights [*batch, n_dofs, n_basis]`, `tau []`
        -> `Trajectory` of `[*batch, T, n_dofs]` tensors. Memory is time-major (`[T, *batch, n_dofs]` strides,
        so one time step of every episode is contiguous, as a simulator reads it); call `.contiguous()` for
        episode-major memory.
        """
        n_steps, dt = self._check_steps(n_steps, dt)
        method = _rollout_method(method, coupling)
        d = self.n_dofs
        w = self.weights if weights is None else self._check_override(weights, "weights", (d, self.n_basis))
        g = self.goal if goal is None else self._check_override(goal, "goal", (d,))
        start = self.y0 if y0 is None else self._check_override(y0, "y0", (d,))
        v0 = self.yd0 if yd0 is None else self._check_override(yd0, "yd0", (d,))
        tau = self._resolve_tau(tau)
        effective = w * self.amplitude(g - start)[..., None]
        if method == "basis":
            return self._rollout_basis(n_steps, dt, tau, effective, g, start, v0)
        coupling = torch.zeros((), dtype=w.dtype, device=w.device).expand(n_steps, d) if coupling is None else \
            self._check_override(coupling, "coupling", (n_steps, d))
        return self._rollout_steps(n_steps, dt, tau, effective, g, start, v0, coupling)

    def _rollout_basis(self, n_steps, dt, tau, effective, g, start, v0) -> Trajectory:
        """`trajectory_basis @ (w s, g, y0, yd0)`, as one matrix product or chunk by chunk in time.

        Chunked: the forcing features are local in time, the trajectory basis is not (the transformation system
        integrates them), but the state carries the past. Over a chunk of `L = _CHUNK` steps from `t_s`, the
        rollout is the rollout of `L` steps that starts at `t_s` from `(y(t_s), y'(t_s))` (2 columns of its basis,
        `_build_basis(L, dt, tau, t_s)`), plus the goal input (1 column), plus the responses to the forcing
        features active in the chunk (`W` columns). The start states are rows of the trajectory basis at the
        chunks' first steps (one small product `[2 C, P] @ [P, N]`, exact as the one product's own rows), so no
        error carries from chunk to chunk. A feature is active in a chunk where its value exceeds `eps(dtype)`
        times its peak over the rollout; the dropped ones' contribution lies below the product's own rounding:
        measured (7 DoFs, 50 basis functions, weights 100 x N(0, 1), 1000 steps, against the one product in
        float64), it changes a rollout by at most 4e-8 of its scale (max |pos|, |vel|, |acc| of each DoF over time)
        under float32's rule, where the float32 product itself rounds by up to 3e-5, and by 2e-16 under float64's
        (RhythmicDMP 2e-7 under float32's rule, rounding 4e-7; 5e-16 under float64's). The active features of a
        chunk are a range in the (cyclic) order of the kernels, so each chunk reads a window of `W` consecutive
        forcing weights, `W` the widest chunk's range (14 of 50 in float32, 23 in float64 at 1000 steps, dt = 1 ms,
        tau = 1 s). Each chunk is one product per block of `_CHUNK_COLUMNS` columns, written into its time slice
        of the time-major output: nothing is copied afterwards.

        Dispatch, measured on one CPU core (AMD EPYC, MKL), float32 and float64, 7 DoFs, 50 basis functions: the
        chunked product runs when no autograd graph is recorded (the one product serves autograd, `tau` that
        requires grad included), `T > _CHUNK`, `batch x n_dofs >= _CHUNKED_MIN_COLUMNS` (at 64 columns and
        300 steps the chunks took 1.08 x the one product's time, at 126 columns at most 0.93 x where the width
        rule admits them) and the chunks' width `W + 3` is at most `_CHUNKED_MAX_WIDTH` of `n_basis + 3` (at 0.53,
        300 steps: 0.73-0.93 x; at 0.7: 0.92-1.0 x; at 0.74, RhythmicDMP with 20 kernels: 0.82-1.26 x). At batch
        1024 and 1000 steps they took 11.4 ms against 24.3 ms in float32, 31.6 against 41.8 ms in float64;
        `L = 100` was measured against 20-200 (flat within noise from 20 to 100, slower from 125), the column
        blocks at 4096 episodes (43 against 54 ms unblocked).
        Narrow windows need many kernels: with 20 Gaussian kernels every one of them still exceeds `eps x` its
        peak at the end of a movement (their tails at `x -> 0` are `exp(-1 / (1 - exp(-alpha_x / (n - 1)))^2)`).

        Shapes: `effective [*batch, n_dofs, n_basis]`, `g, start, v0 [*batch, n_dofs]` -> `Trajectory`.
        """
        batch = torch.broadcast_shapes(effective.shape[:-2], g.shape[:-1], start.shape[:-1], v0.shape[:-1])
        shape = (*batch, self.n_dofs)
        coefficients = torch.cat(
            [effective.expand(*shape, self.n_basis), g.expand(shape)[..., None], start.expand(shape)[..., None],
             v0.expand(shape)[..., None]],
            dim=-1,
        ).view(-1, self.n_basis + 3)  # [batch * n_dofs, P]
        basis = self.trajectory_basis(n_steps, dt, tau)  # [3, T, P]
        graph = coefficients.requires_grad or basis.requires_grad
        chunks = None
        if not graph and n_steps > _CHUNK and coefficients.shape[0] >= _CHUNKED_MIN_COLUMNS:
            chunks = self._chunked_basis(n_steps, dt, tau)
        if chunks is not None and chunks.blocks.shape[-1] <= _CHUNKED_MAX_WIDTH * basis.shape[-1]:
            out = _chunked_product(chunks, coefficients, n_steps)  # [3, T, batch * n_dofs]
        else:
            out = basis.view(3 * n_steps, -1) @ coefficients.T  # [3T, batch * n_dofs]
        out = out.view(3, n_steps, *shape).movedim(1, -2)  # time-major buffer viewed as [3, *batch, T, n_dofs]
        return Trajectory(*out.unbind(0))

    def _rollout_steps(self, n_steps, dt, tau, effective, g, start, v0, coupling) -> Trajectory:
        dtype = self.weights.dtype
        A = transformation_matrix(self.alpha_z, self.beta_z, dtype=tau.dtype, device=tau.device)
        block = min(n_steps, _BLOCK)
        transition = _block_transition(A, dt / tau, block).to(dtype)  # [2, block + 1, block + 2]
        A, tau = A.to(dtype), tau.to(dtype)
        batch = torch.broadcast_shapes(effective.shape[:-2], g.shape[:-1], start.shape[:-1], v0.shape[:-1],
                                       coupling.shape[:-2])
        shape = (*batch, self.n_dofs)
        # held inputs u_k = alpha_z beta_z g + f_k + C_k, time-major: [T, batch * n_dofs]
        forcing = self.forcing_features(n_steps, dt, tau) @ effective.expand(*shape, self.n_basis).reshape(-1, self.n_basis).T
        coupling = coupling.expand(*batch, n_steps, self.n_dofs).movedim(-2, 0).reshape(n_steps, -1)
        inputs = self.alpha_z * self.beta_z * g.expand(shape).reshape(-1) + forcing + coupling
        state = torch.stack([start.expand(shape).reshape(-1), (tau * v0).expand(shape).reshape(-1)])  # s_0
        maps = {n: transition[:, : n + 1, : n + 2].reshape(2 * (n + 1), n + 2) for n in {block, (n_steps - 1) % block + 1}}
        states = []
        for k in range(0, n_steps, block):  # s_{k+j}, j = 0 .. n, from s_k and u_k .. u_{k+n-1}
            u = inputs[k : k + block]
            n = u.shape[0]
            out = (maps[n] @ torch.cat([state, u])).view(2, n + 1, -1)
            states.append(out[:, :n])
            state = out[:, n]
        y, z = torch.cat(states, dim=1).view(2, n_steps, *shape).movedim(1, -2)  # time-major [*batch, T, n_dofs]
        return Trajectory(*_kinematics(A, tau, y, z, inputs.view(n_steps, *shape).movedim(0, -2)))

    # ------------------------------------------------------------------ imitation
    _derivative = staticmethod(finite_difference)  # velocity estimate of a sampled demonstration

    @staticmethod
    def _demonstration_tau(n_steps: int, dt: float) -> float:
        """Temporal scale of a demonstration of `n_steps` samples: its duration `(T - 1) dt`."""
        return (n_steps - 1) * dt

    @staticmethod
    def _demonstration_goal(demo: torch.Tensor) -> torch.Tensor:
        """Goal of a demonstration `[*batch, T, n_dofs]`: its last sample."""
        return demo[..., -1, :]

    @classmethod
    def from_demonstration(
        cls,
        demo,
        dt: float,
        n_basis: int,
        vel=None,
        acc=None,
        ridge: float = 1e-8,
        *,
        tau=None,
        **kwargs,
    ) -> "DMP":
        """Fit a DMP to one or many demonstrations with one batched ridge least-squares solve.

        The forcing target is the transformation system solved for `f` along the demonstration,
        `f_target(t_k) = tau^2 y''_k - alpha_z (beta_z (g - y_k) - tau y'_k)` with `g = y_{T-1}`, `y0 = y_0`,
        `yd0 = y'_0`, `tau = (T - 1) dt` unless given; the weights minimise
        `sum_k (phi(t_k)^T w (g - y0) - f_target(t_k))^2 + ridge ||w||^2` (Ijspeert et al. 2013, Sect. 2.1.4).
        Velocities and accelerations default to second-order finite differences of `demo`; the target is then a
        linear map of the demonstration, `f_target = L y - alpha_z beta_z g`, and its projection on the
        features `X^T f_target = (L^T X)^T y - ...` is one matrix product with the demonstrations (the adjoint
        `L^T X`, built by autograd, is cached per sample grid and DMP constants), so the demonstrations are read once.

        Shapes: `demo, vel, acc [*batch, T, n_dofs]` (or a sequence of `[T, n_dofs]`) -> a DMP with
        `weights [*batch, n_dofs, n_basis]`. Extra keyword arguments go to the constructor.
        """
        demo = check_demonstration(demo, "demo", finite=False)
        n_steps, dt = cls._check_steps(demo.shape[-2], dt)
        time_major = demo.movedim(-2, 0).reshape(n_steps, -1)  # one pass: [T, batch * n_dofs], as a GEMM reads it
        extent, goal = _range(time_major), cls._demonstration_goal(demo)
        if not (bool(torch.isfinite(extent).all()) and bool(torch.isfinite(goal).all())):
            check_demonstration(demo, "demo")  # raises, naming the batch index (the fit checks the other samples)
        tau = cls._demonstration_tau(n_steps, dt) if tau is None else tau
        dmp = cls(demo.shape[-1], n_basis, goal=goal, y0=demo[..., 0, :], tau=tau, dtype=demo.dtype,
                  device=demo.device, **kwargs)
        dmp._imitate(demo, time_major, vel, acc, dt, ridge, extent.view(demo.shape[:-2] + demo.shape[-1:]))
        return dmp

    def _imitate(self, pos: torch.Tensor, time_major: torch.Tensor, vel, acc, dt: float, ridge: float,
                 extent: torch.Tensor) -> None:
        """Set `yd0` and the weights from demonstrations `pos [*batch, T, n_dofs]` (also laid out time-major,
        `[T, batch * n_dofs]`) with ranges `extent [*batch, n_dofs]` (see `from_demonstration`)."""
        work = _work_dtype(pos.device, pos.dtype)
        tau, n_steps = self.tau.to(work), pos.shape[-2]
        g, y0 = self.goal.detach(), self.y0.detach()
        features, adjoint = self._imitation_operators(n_steps, dt, tau)  # X [T, n_basis], [L^T X, D^T e_0]
        ab = self.alpha_z * self.beta_z
        if vel is None and acc is None:
            adjoint = adjoint.to(pos.dtype)
            out = (adjoint.T @ time_major).view(-1, *extent.shape).movedim(0, -2)  # (X^T L y, y'_0): one GEMM
            projected = out[..., :-1, :] - ab * features.sum(0).to(pos.dtype)[:, None] * g[..., None, :]
            yd0 = out[..., -1, :]
        else:
            vel = self._derivative(pos, dt) if vel is None else check_derivative(vel, pos, "vel")
            acc = self._derivative(vel, dt) if acc is None else check_derivative(acc, pos, "acc")
            target = self._forcing_target(g[..., None, :] - pos, vel, acc, tau.to(pos.dtype))
            projected = features.T.to(pos.dtype) @ target
            yd0 = vel[..., 0, :]
        if not bool(torch.isfinite(projected).all()):  # a NaN or inf sample reaches every projection of its DoF
            check_demonstration(pos, "demo")  # raises, naming the batch index
        self.yd0 = yd0.clone()
        self._fit_forcing(projected, features, g - y0, extent, ridge)

    def _imitation_operators(self, n_steps: int, dt: float, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The features `X [T, n_basis]` at the sample times and the adjoint `[L^T X, D^T e_0] [T, n_basis + 1]`,
        cached per (class, T, dt, tau, dtype, device, gains and kernels) for every DMP: imitating many batches
        of demonstrations of one length builds them once."""
        key = (type(self), n_steps, dt, float(tau), tau.dtype, tau.device, self._basis_settings())
        if key in _OPERATORS:
            _OPERATORS.move_to_end(key)
            return _OPERATORS[key]
        with torch.inference_mode(False), torch.no_grad():  # cached tensors must serve autograd later on too
            features = self._features_at(self._sample_times(n_steps, dt, tau.dtype), tau)
            _OPERATORS[key] = features, self._target_adjoint(features, dt, tau)
        if len(_OPERATORS) > 8:
            _OPERATORS.popitem(last=False)
        return _OPERATORS[key]

    def _target_adjoint(self, features: torch.Tensor, dt: float, tau: torch.Tensor) -> torch.Tensor:
        """`[L^T X, D^T e_0] [T, n_basis + 1]`: the adjoints of the forcing target's linear part
        `L y = tau^2 D D y + alpha_z tau D y + alpha_z beta_z y` applied to the features `X`, and of the first
        velocity sample `(D y)_0` (`D` the finite-difference derivative), by one backward pass."""
        with torch.inference_mode(False), torch.enable_grad():
            y = torch.zeros(features.shape[0], features.shape[1] + 1, dtype=features.dtype, device=features.device,
                            requires_grad=True)
            vel = self._derivative(y, dt)
            linear = tau**2 * self._derivative(vel, dt) + self.alpha_z * tau * vel + self.alpha_z * self.beta_z * y
            (adjoint,) = torch.autograd.grad((linear[:, :-1] * features).sum() + vel[0, -1], y)
        return adjoint


_OPERATORS: OrderedDict = OrderedDict()  # imitation operators, see DMP._imitation_operators


class _Chunks(NamedTuple):
    """The chunked form of a trajectory basis (`DMP._build_chunks`), for `C` chunks of `length` steps.

    `starts [2 C, P]`: the basis rows of `(y, y')` at each chunk's first step; `columns [C, W + 3]`: the columns
    of `(coefficients [N, P], start states [N, 2 C])` each chunk reads (its window of forcing weights, the
    goal, its start state); `blocks [C, 3, length, W + 3]`: each chunk's (pos, vel, acc) basis on those columns.
    """

    length: int
    starts: torch.Tensor
    columns: torch.Tensor
    blocks: torch.Tensor


def _chunked_product(chunks: _Chunks, coefficients: torch.Tensor, n_steps: int) -> torch.Tensor:
    """`trajectory_basis @ coefficients^T` chunk by chunk, each chunk's product written into its time slice.
    Shapes: `coefficients [N, P]` -> `[3, T, N]`."""
    rows = coefficients.T
    rows = torch.cat([rows, chunks.starts @ rows])  # the coefficients and every chunk's start state: [P + 2 C, N]
    operands = rows.index_select(0, chunks.columns.flatten()).view(*chunks.columns.shape, -1)  # [C, W + 3, N]
    n = rows.shape[1]
    out = rows.new_empty(3, n_steps, n)
    for c, first in enumerate(range(0, n_steps, chunks.length)):
        block = chunks.blocks[c, :, : n_steps - first]  # [3, L, W + 3]; the last chunk may be shorter
        for j in range(0, n, _CHUNK_COLUMNS):  # column blocks small enough for the GEMM to keep them in cache
            torch.bmm(block, operands[c, :, j : j + _CHUNK_COLUMNS].expand(3, -1, -1),
                      out=out[:, first : first + chunks.length, j : j + _CHUNK_COLUMNS])
    return out


def _range(time_major: torch.Tensor) -> torch.Tensor:
    """Range (max - min over time) of every column of `[T, n]`, read off every `(T // 64)`-th sample and the
    last one: the amplitude rule's measure of how far a demonstration moves, at a small part of a pass."""
    stride = max(1, time_major.shape[0] // 64)
    samples = torch.cat([time_major[::stride], time_major[-1:]])
    return samples.amax(0) - samples.amin(0)


def _rollout_method(method, coupling) -> str:
    """The rollout path: `method` if given (`"basis"` refuses a coupling term), else basis without coupling."""
    if method is None:
        return "basis" if coupling is None else "zoh"
    if method not in ("basis", "zoh"):
        raise ValueError(f"method: expected 'basis', 'zoh' or None (automatic), got {method!r}")
    if method == "basis" and coupling is not None:
        raise ValueError("method: 'basis' rolls out without coupling; use method='zoh' (or None) with a coupling term")
    return method
