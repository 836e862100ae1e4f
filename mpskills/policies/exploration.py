"""Exploration scales in the units of a primitive's output, for a search over its flat parameters."""

from __future__ import annotations

import torch


def _check_positive(name: str, value) -> None:
    """ValueError naming ``name`` unless ``value`` is a positive finite number."""
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0 < value < float("inf")):
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")


def rollout_sensitivity_std(primitive, n_steps: int, dt: float, scale: float, rotation_scale: float | None = None
                            ) -> torch.Tensor:
    r"""Std ``[P]`` of a search over ``primitive``'s flat parameters such that each moves its rollout by ``~scale``.

    For parameter ``theta_i`` of ``primitive.get_parameters()`` and the rollout's path ``y_t`` (``pos`` of a ``DMP`` or
    ``PoseDMP``; the rotation angle of ``quat``, ``2 |d quat|``, of a ``QuaternionDMP`` or ``PoseDMP``), by one
    batched rollout of ``P + 1`` parameter vectors (finite differences: exact for the weights and goal of a DMP,
    whose rollout is affine in them; steps: ``1e-3 max(|theta_i|, 1)`` for each goal coordinate,
    ``1e-3 max(max_j |w_j|, 1)`` for every weight),
    ``std_i = 1 / max_t sqrt(|d y_t / d theta_i|^2 / scale^2 + |2 d quat_t / d theta_i|^2 / rotation_scale^2)``,
    i.e. one standard deviation of ``theta_i`` changes the reference by at most ``scale`` (output units: rad of a
    joint, m of a position) and ``rotation_scale`` (rad; defaults to ``scale``). This is the "natural scale" of a
    primitive's weights, which otherwise depends on the gains, the basis widths and the amplitude scaling.

    Shapes: returns ``[P]`` with the primitive's dtype/device.
    """
    rotation_scale = scale if rotation_scale is None else rotation_scale
    for name, value in (("dt", dt), ("scale", scale), ("rotation_scale", rotation_scale)):
        _check_positive(name, value)
    if not isinstance(n_steps, int) or isinstance(n_steps, bool) or n_steps < 1:
        raise ValueError(f"n_steps: expected a positive int, got {n_steps!r}")
    theta = primitive.get_parameters()
    if theta.ndim != 1:
        raise ValueError(f"primitive: expected one primitive (parameters [P]), got parameters {tuple(theta.shape)}")
    # the weights share one step, 1e-3 x their largest magnitude (at least 1e-3); each goal coordinate takes 1e-3 x
    # its own: a goal rotation vector (0 at the start) would otherwise turn by the weights' step, far outside the
    # range where the orientation's rollout is linear in it
    step = torch.cat([1e-3 * (block.abs().max() if name == "weights" else block.abs()).clamp_min(1.0).expand_as(block)
                      for name, block in zip(primitive.parameter_names, theta.split(primitive._block_sizes()))])
    thetas = torch.cat([theta[None], theta + torch.diag(step)])
    with torch.no_grad():
        out = primitive.rollout(n_steps, dt, **primitive.unflatten(thetas))
    squared = torch.zeros(theta.shape[0], n_steps, dtype=theta.dtype, device=theta.device)
    if hasattr(out, "pos"):
        squared += ((out.pos[1:] - out.pos[:1]) / step[:, None, None]).square().sum(-1) / scale**2
    if hasattr(out, "quat"):
        squared += (2 * (out.quat[1:] - out.quat[:1]) / step[:, None, None]).square().sum(-1) / rotation_scale**2
    peak = squared.sqrt().amax(-1)
    return 1.0 / peak.clamp_min(torch.finfo(peak.dtype).tiny)


def steady_state_std(dmp, scale: float) -> torch.Tensor:
    r"""Std ``[n_dofs * n_basis]`` of a search over a ``DMP``'s weights: each moves its attractor by ``~scale``.

    A weight ``w_i`` held by the forcing term shifts the transformation system's steady state by
    ``w_i a_d / (alpha_z beta_z)``, with ``a_d`` the forcing amplitude of its DoF (``g - y0`` where amplitude
    scaling applies, else 1), so ``std = scale alpha_z beta_z / |a_d|`` for every weight of DoF ``d``, flattened
    row-major as ``dmp.get_parameters()`` with ``parameter_names = ("weights",)``. Unlike
    ``rollout_sensitivity_std`` it treats every basis function alike, whatever the horizon.

    Shapes: returns ``[n_dofs * n_basis]`` with the DMP's dtype/device.
    """
    _check_positive("scale", scale)
    amplitude = dmp.amplitude(dmp.goal - dmp.y0).detach().abs()
    if not bool((amplitude > 0).all()):
        raise ValueError(f"dmp: DoFs {torch.nonzero(amplitude == 0).flatten().tolist()} are amplitude-scaled and have "
                         "goal == y0: their weights have no effect (no forcing), so no std of them moves the attractor")
    per_dof = scale * dmp.alpha_z * dmp.beta_z / amplitude
    return per_dof[:, None].expand(dmp.n_dofs, dmp.n_basis).reshape(-1)
