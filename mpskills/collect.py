"""TorchRL collectors that yield complete fixed-horizon episodes: one process, several processes, a Ray cluster."""

from __future__ import annotations

from typing import Callable

from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType

BACKENDS = ("local", "multiprocess", "ray")


class EpisodeBatch:
    """Collector ``postproc``: frames ``[*envs, k T]`` (each env ran k whole episodes) -> episodes ``[B, T]``."""

    def __init__(self, horizon: int):
        self.horizon = horizon

    def __call__(self, frames: TensorDictBase) -> TensorDictBase:
        return frames.reshape(-1, self.horizon)


def _probe(env_fn: Callable) -> tuple[int, int]:
    """``(num_envs, horizon)`` of the environments ``env_fn`` builds."""
    env = env_fn()
    try:
        return env.batch_size.numel(), env.horizon
    finally:
        env.close()


def make_collector(
    env_fn: Callable,
    policy,
    episodes_per_batch: int,
    backend: str = "local",
    *,
    num_workers: int = 2,
    total_batches: int | None = None,
    seed: int | None = None,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    ray_address: str | None = None,
    ray_init_config: dict | None = None,
    **collector_kwargs,
):
    """A TorchRL collector whose every batch is ``episodes_per_batch`` complete episodes, ``[B, T]``.

    ``env_fn()`` builds a fixed-horizon ``BatchedMujocoEnv`` (e.g. ``functools.partial(make_env,
    "via_point", robot="planar3", num_envs=64)``; a picklable callable for the process and Ray backends).
    Every environment of every worker runs ``k = B / (workers * num_envs)`` whole episodes per batch,
    starting from a reset (``reset_at_each_iter``), so the frames ``[*envs, k T]`` reshape exactly into
    episodes ``[B, T]`` (the ``EpisodeBatch`` postproc).

    Backends: ``"local"`` (``torchrl.collectors.Collector`` in this process: it runs ``policy`` itself, so
    in-place updates are seen at once), ``"multiprocess"`` (``MultiSyncCollector`` over ``num_workers``
    processes) and ``"ray"`` (``RayCollector`` with ``num_workers`` remote collectors, on
    ``ray.init(address=ray_address, **ray_init_config)``: a local cluster by default). Policy weights reach
    the workers before every batch (``update_at_each_batch`` / ``update_after_each_batch``), i.e. after
    every learner update; ``collector.update_policy_weights_()`` pushes them at any other time. TorchRL
starts worker processes with ``spawn`` (each imports torch, TorchRL and MuJoCo afresh: tens of seconds
on a loaded machine, and the calling script needs an ``if __name__ == "__main__":`` guard) unless the
program chose another start method (``multiprocessing.set_start_method("fork")``). A policy given an
explicit ``generator`` would repeat the same draws in every worker: leave it ``None`` there (TorchRL
seeds each worker's global generator from ``seed``).

    Args:
        env_fn: builds one environment (``batch_size=[num_envs]``, attribute ``horizon``).
        policy: a TensorDict module writing ``"action"`` (e.g. ``DMPPolicy``).
        episodes_per_batch: ``B``, a multiple of ``workers * num_envs``.
        backend: one of ``BACKENDS``.
        num_workers: processes / remote collectors (ignored by ``"local"``).
        total_batches: number of batches to yield (``None``: endless).
        seed: seeds the environments (and, in worker processes, torch's global generator).
        exploration_type: TorchRL exploration type during collection (``DETERMINISTIC`` evaluates the mean).
        collector_kwargs: passed on to the TorchRL collector.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    workers = 1 if backend == "local" else num_workers
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"num_workers must be a positive int, got {num_workers!r}")
    num_envs, horizon = _probe(env_fn)
    if not isinstance(episodes_per_batch, int) or episodes_per_batch < 1 or episodes_per_batch % (workers * num_envs):
        raise ValueError(
            f"episodes_per_batch must be a positive multiple of workers * num_envs = {workers} * {num_envs}, "
            f"got {episodes_per_batch!r}"
        )
    if total_batches is not None and (not isinstance(total_batches, int) or total_batches < 1):
        raise ValueError(f"total_batches must be a positive int or None, got {total_batches!r}")
    frames = episodes_per_batch * horizon
    common = dict(
        frames_per_batch=frames,
        total_frames=-1 if total_batches is None else total_batches * frames,
        reset_at_each_iter=True,
        split_trajs=False,
        exploration_type=exploration_type,
        postproc=EpisodeBatch(horizon),
        **collector_kwargs,
    )
    local = dict(auto_register_policy_transforms=False, use_buffers=True)
    if backend == "local":
        from torchrl.collectors import Collector

        collector = Collector(env_fn, policy, **local, **common)
    elif backend == "multiprocess":
        from torchrl.collectors import MultiSyncCollector

        collector = MultiSyncCollector(
            [env_fn] * workers, policy, cat_results=0, update_at_each_batch=True, **local, **common
        )
    else:
        collector = _ray_collector(env_fn, policy, workers, ray_address, ray_init_config, common)
    if seed is not None:
        collector.set_seed(seed)
    return collector


def _ray_collector(env_fn, policy, workers, address, init_config, common):
    """``RayCollector`` with ``workers`` one-CPU remote collectors and synchronous batches.

    The collector connects to the cluster at ``address`` (``None``: a new local one) unless Ray is
    already initialised in this process, and releases what it started on ``shutdown()``.
    """
    from torchrl.collectors.distributed import RayCollector

    collector = RayCollector(
        [env_fn] * workers,
        policy,
        num_collectors=workers,
        sync=True,
        update_after_each_batch=True,
        remote_configs={"num_cpus": 1},
        collector_kwargs={"auto_register_policy_transforms": False},
        ray_init_config={"address": address, **(init_config or {})},
        **common,
    )
    collector.update_policy_weights_()  # starts the weight sync: the workers run the caller's policy from batch 1
    return collector
