"""Rhythmic dynamic movement primitives: the discrete DMP's transformation system driven by a limit-cycle
canonical system and von Mises kernels."""

from __future__ import annotations

import math

import torch

from .basis import normalised_von_mises, von_mises_centres
from .dmp import DMP
from .imitation import periodic_finite_difference


class RhythmicDMP(DMP):
    """Rhythmic DMP for `n_dofs` DoFs and any leading batch shape: a periodic movement around the anchor `g`.

    Transformation system as in `DMP` (Ijspeert et al., Neural Comput. 2013, Sect. 2.1.2; Peters & Schaal,
    ICONIP 2007, Sect. 2.1): `tau z' = alpha_z (beta_z (g - y) - z) + f + C`, `tau y' = z`, with
    `f(phi, r) = sum_i psi_i(phi) w_i / sum_i psi_i(phi) * r`, von Mises kernels
    `psi_i(phi) = exp(h_i (cos(phi - c_i) - 1))` (`von_mises_centres`). The canonical system is the polar form
    of a limit-cycle oscillator, `tau phi' = 1`, `tau r' = alpha_r (r0 - r)`, solved exactly:
    `phi(t) = t / tau`, `r(t) = r0 + (r_start - r0) exp(-alpha_r t / tau)`; every start `r_start` is attracted
    to the orbit of radius `r0`, which scales the forcing (the oscillation's amplitude). The period is
    `2 pi tau`. `g` is the anchor (centre of oscillation); there is no `(g - y0)` amplitude scaling.

    The time discretisation, the two rollout paths and the parameters are those of `DMP`.
    """

    def __init__(self, n_dofs: int, n_basis: int, *, r0: float = 1.0, r_start: float | None = None,
                 alpha_r: float | None = None, **kwargs):
        kwargs["amplitude_scaling"] = False
        super().__init__(n_dofs, n_basis, **kwargs)
        if not r0 > 0:
            raise ValueError(f"r0: expected a positive amplitude, got {r0!r}")
        self.r0 = float(r0)
        self.r_start = self.r0 if r_start is None else float(r_start)
        self.alpha_r = self.alpha_x if alpha_r is None else float(alpha_r)

    @property
    def period(self) -> torch.Tensor:
        """Period `2 pi tau` of the limit cycle (a 0-dim tensor)."""
        return 2 * math.pi * self.tau

    def _basis_settings(self) -> tuple:
        return (*super()._basis_settings(), self.r0, self.r_start, self.alpha_r)

    def _kernel_parameters(self, factory: dict) -> tuple[torch.Tensor, torch.Tensor]:
        return von_mises_centres(self.n_basis, **factory)

    def phase(self, t: torch.Tensor, tau=None) -> torch.Tensor:
        """Phase angle of the canonical system, `phi(t) = t / tau`."""
        return t / (self._tau if tau is None else tau)

    def canonical_amplitude(self, t: torch.Tensor, tau=None) -> torch.Tensor:
        """Amplitude of the canonical system, `r(t) = r0 + (r_start - r0) exp(-alpha_r t / tau)`."""
        tau = self._tau if tau is None else tau
        return self.r0 + (self.r_start - self.r0) * torch.exp(-self.alpha_r * t / tau)

    def _features_at(self, t: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """`psi(phi(t)) / sum psi(phi(t)) * r(t)` at the times `t [T]` -> `[T, n_basis]`."""
        phi = self.phase(t, tau)
        kernels = normalised_von_mises(phi, self.centres.to(phi.dtype), self.widths.to(phi.dtype))
        return kernels * self.canonical_amplitude(t, tau)[..., None]

    # imitation: DMP's, with a periodic derivative, the period's mean as anchor and tau from the period
    _derivative = staticmethod(periodic_finite_difference)

    @staticmethod
    def _demonstration_tau(n_steps: int, dt: float) -> float:
        """`tau = T dt / (2 pi)`: the demonstration is one period of `T` samples."""
        return n_steps * dt / (2 * math.pi)

    @staticmethod
    def _demonstration_goal(demo: torch.Tensor) -> torch.Tensor:
        """The anchor: the period's mean."""
        return demo.mean(-2)

    @classmethod
    def from_demonstration(cls, demo, dt: float, n_basis: int, vel=None, acc=None, ridge: float = 1e-8, *,
                           tau=None, **kwargs) -> "RhythmicDMP":
        """Fit a rhythmic DMP to one period of one or many periodic demonstrations (one batched ridge solve).

        `demo` samples one period at `t_k = k dt`, `k = 0 .. T-1`, without repeating its first sample, so the
        period is `T dt` and `tau = T dt / (2 pi)` unless given. The anchor is the period's mean, `y0`/`yd0` its
        first sample; velocities and accelerations default to central differences that wrap around the
        period. The forcing target and the fit are those of `DMP.from_demonstration` (the same code), with
        `r = r0` (`r_start` defaults to `r0`).

        Shapes: `demo, vel, acc [*batch, T, n_dofs]` (or a sequence of `[T, n_dofs]`) -> weights
        `[*batch, n_dofs, n_basis]`.
        """
        return super().from_demonstration(demo, dt, n_basis, vel, acc, ridge, tau=tau, **kwargs)
