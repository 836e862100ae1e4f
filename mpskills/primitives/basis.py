"""Basis functions of the forcing term: Gaussian kernels in the phase of a discrete DMP, von Mises kernels
in the phase angle of a rhythmic one."""

from __future__ import annotations

import math

import torch


def gaussian_centres(n_basis: int, alpha_x: float, *, dtype=None, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres and widths of the Gaussian kernels of a discrete DMP.

    Centres `c_i = exp(-alpha_x * linspace(0, 1, n))` lie where the canonical system `x(t) = exp(-alpha_x t / tau)`
    passes at equally spaced times in `[0, tau]` (Ijspeert et al., Neural Comput. 2013). Widths follow the
    centre spacing, `h_i = 1 / (c_{i+1} - c_i)^2` with the last width repeating the one before it, so that
    neighbouring kernels cross at `exp(-1/4) = 0.78` of their peak whatever the number of kernels
    (a single kernel gets `h = 1`).

    Returns `(centres [n_basis], widths [n_basis])`.
    """
    if int(n_basis) != n_basis or n_basis < 1:
        raise ValueError(f"n_basis: expected a positive integer, got {n_basis!r}")
    centres = torch.exp(-alpha_x * torch.linspace(0.0, 1.0, n_basis, dtype=torch.float64, device=device))
    if n_basis == 1:
        widths = torch.ones(1, dtype=torch.float64, device=device)
    else:
        widths = 1.0 / torch.diff(centres) ** 2
        widths = torch.cat([widths, widths[-1:]])
    dtype = dtype or torch.get_default_dtype()
    return centres.to(dtype), widths.to(dtype)


def normalised_gaussians(x: torch.Tensor, centres: torch.Tensor, widths: torch.Tensor) -> torch.Tensor:
    """Normalised Gaussian kernels `psi_i(x) / sum_j psi_j(x)`, `psi_i(x) = exp(-h_i (x - c_i)^2)`.

    Computed as a softmax of the log-kernels, so it stays finite however far `x` is from every centre.

    Shapes: `x [*]`, `centres, widths [n_basis]` -> `[*, n_basis]`.
    """
    return torch.softmax(-widths * (x[..., None] - centres) ** 2, dim=-1)


def von_mises_centres(n_basis: int, *, dtype=None, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres and concentrations of the von Mises kernels of a rhythmic DMP.

    Centres `c_i = 2 pi i / n` are equally spaced on the circle; concentrations `h_i = 2.5 n^2 / (2 pi)^2`
    make neighbouring kernels cross at `exp(h (cos(pi / n) - 1)) ~ exp(-2.5 / 8) = 0.73` of their peak
    (kernels `psi_i = exp(h_i (cos(phi - c_i) - 1))`, Ijspeert et al., Neural Comput. 2013, Sect. 2.1.2).

    Returns `(centres [n_basis], concentrations [n_basis])`.
    """
    if int(n_basis) != n_basis or n_basis < 1:
        raise ValueError(f"n_basis: expected a positive integer, got {n_basis!r}")
    dtype = dtype or torch.get_default_dtype()
    centres = torch.arange(n_basis, dtype=dtype, device=device) * (2 * math.pi / n_basis)
    concentrations = torch.full((n_basis,), 2.5 * n_basis**2 / (2 * math.pi) ** 2, dtype=dtype, device=device)
    return centres, concentrations


def normalised_von_mises(phi: torch.Tensor, centres: torch.Tensor, concentrations: torch.Tensor) -> torch.Tensor:
    """Normalised von Mises kernels `psi_i(phi) / sum_j psi_j(phi)`, `psi_i = exp(h_i (cos(phi - c_i) - 1))`.

    Shapes: `phi [*]`, `centres, concentrations [n_basis]` -> `[*, n_basis]`.
    """
    return torch.softmax(concentrations * (torch.cos(phi[..., None] - centres) - 1.0), dim=-1)
