"""One flat-parameter interface for every movement primitive: the vector `theta` that policies explore and
learners update, and its mapping to the keyword overrides of the primitive's `rollout`."""

from __future__ import annotations

import math

import torch


class FlatParameters:
    """Mixin giving a primitive a flat parameter vector `theta [P]` over its explored parameters.

    `parameter_names` (settable) lists the explored parameters in order; `theta` is their concatenation, each
    block flattened row-major (e.g. `weights [n_dofs, n_basis]` then `goal [n_dofs]`). A subclass names the
    blocks it offers in `_parameter_choices` and defines, per block name:

    - `_block_shape(name) -> tuple`: the block's shape without batch dimensions;
    - `_read_block(name) -> [*batch, *shape]`: its current value (coordinates of the primitive's state);
    - `_write_block(name, value [*batch, *shape])`: set the primitive's state to those coordinates, in place;
    - `_block_overrides(name, value [*batch, *shape]) -> dict`: the `rollout` keyword overrides they stand for.

    `set_parameters(get_parameters())` leaves the primitive unchanged, and
    `rollout(n, dt, **unflatten(get_parameters()))` equals `rollout(n, dt)`.
    """

    _parameter_choices: tuple[str, ...] = ("weights",)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Names of the explored parameters, in the order of `theta` (default `("weights",)`)."""
        return self.__dict__.get("_parameter_names", ("weights",))

    @parameter_names.setter
    def parameter_names(self, names) -> None:
        names = (names,) if isinstance(names, str) else tuple(names)
        if not names or set(names) - set(self._parameter_choices) or len(set(names)) != len(names):
            raise ValueError(
                f"parameter_names: expected distinct names from {self._parameter_choices}, got {names!r}")
        self.__dict__["_parameter_names"] = names

    def _block_sizes(self) -> list[int]:
        return [math.prod(self._block_shape(name)) for name in self.parameter_names]

    @property
    def n_parameters(self) -> int:
        """Length `P` of `theta`."""
        return sum(self._block_sizes())

    def get_parameters(self) -> torch.Tensor:
        """The explored parameters' current values as one detached vector `[*batch, P]` (`[P]` without batch)."""
        with torch.no_grad():
            blocks = [self._read_block(name) for name in self.parameter_names]
            batch = torch.broadcast_shapes(*(b.shape[: b.dim() - len(self._block_shape(n))]
                                             for b, n in zip(blocks, self.parameter_names)))
            return torch.cat([b.expand(*batch, *b.shape[b.dim() - len(self._block_shape(n)):]).reshape(*batch, -1)
                              for b, n in zip(blocks, self.parameter_names)], dim=-1).clone()

    def set_parameters(self, theta) -> None:
        """Set the explored parameters in place (no autograd) from `theta [*batch, P]`."""
        with torch.no_grad():
            for name, value in self._split(theta).items():
                self._write_block(name, value)

    def unflatten(self, theta: torch.Tensor) -> dict:
        """`theta [*batch, P]` -> keyword overrides of `rollout` (e.g. `{"weights": [*batch, n_dofs, n_basis]}`)."""
        overrides = {}
        for name, value in self._split(theta).items():
            overrides.update(self._block_overrides(name, value))
        return overrides

    def _split(self, theta) -> dict:
        """`theta [*batch, P]` -> `{name: [*batch, *shape]}`, ValueError naming theta on a wrong last dimension."""
        like = self._parameter_like()
        theta = torch.as_tensor(theta, dtype=like.dtype, device=like.device)
        sizes = self._block_sizes()
        if theta.dim() < 1 or theta.shape[-1] != sum(sizes):
            raise ValueError(f"theta: expected shape [*batch, {sum(sizes)}] (parameters {self.parameter_names}), "
                             f"got {tuple(theta.shape)}")
        parts = theta.split(sizes, dim=-1)
        return {name: part.reshape(*theta.shape[:-1], *self._block_shape(name))
                for name, part in zip(self.parameter_names, parts)}

    def _parameter_like(self) -> torch.Tensor:
        """A tensor with the primitive's dtype and device."""
        return next(self.parameters())


def _copy_into(parameter: torch.Tensor, value: torch.Tensor) -> None:
    """`parameter.copy_(value)` in place, ValueError naming theta unless `value` broadcasts to its shape."""
    try:
        fits = torch.broadcast_shapes(value.shape, parameter.shape) == parameter.shape
    except RuntimeError:
        fits = False
    if not fits:
        raise ValueError(f"theta: expected a batch shape that broadcasts to the primitive's "
                         f"{tuple(parameter.shape)}, got a block of shape {tuple(value.shape)}")
    parameter.copy_(value)
