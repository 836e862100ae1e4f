"""TorchRL collectors that yield complete fixed-horizon episodes: one process, several processes, a Ray cluster.

Whatever the backend and the number of workers, batch ``t`` holds the same episodes, in the same order:
the global episodes ``t B .. t B + B - 1`` of ``mpskills.sim.BatchedMujocoEnv``'s numbering, each drawing its
start perturbation and its exploration from its own key (``mpskills.random``).
"""

from __future__ import annotations

import gc
import multiprocessing
import multiprocessing.util
import os
import signal
import sys
import threading
from contextlib import contextmanager
from typing import Callable

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs.utils import ExplorationType, _aggregate_end_of_traj, set_exploration_type

BACKENDS = ("local", "multiprocess", "ray")


class EpisodeBatch:
    """Collector ``postproc``: frames ``[*workers, envs, k T]`` (each env ran k whole episodes) -> episodes ``[B, T]``
    sorted by their global number ``"episode"``, so that row ``i`` of batch ``t`` is episode ``t B + i``.

    A row holding more than one episode number (an episode the task's ``_terminated`` ended before the horizon, and
    the next one that began in its row) raises a ``ValueError``: the batches are fixed-horizon episodes."""

    def __init__(self, horizon: int):
        self.horizon = horizon

    def __call__(self, frames: TensorDictBase) -> TensorDictBase:
        episodes = frames.reshape(-1, self.horizon)
        numbers = episodes["episode"][..., 0]
        if not bool((numbers == numbers[:, :1]).all()):
            row = int((numbers != numbers[:, :1]).any(1).nonzero()[0, 0])
            raise ValueError(f"episodes: a row of {self.horizon} steps holds the episodes "
                             f"{numbers[row].unique().tolist()}: an episode ended before the horizon (the task's "
                             f"_terminated), and make_collector's batches hold fixed-horizon episodes")
        number = numbers[:, 0]
        if bool((number[1:] > number[:-1]).all()):  # already in order (one env, or workers holding consecutive slots)
            return episodes
        return episodes[number.argsort()]


def trajectory_ids(first: torch.Tensor, ends: torch.Tensor, pool) -> tuple[torch.Tensor, torch.Tensor]:
    """TorchRL's ``("collector", "traj_ids")`` of a batch, from its end-of-trajectory flags, in one pass.

    ``first`` ``[*E]``: each env's trajectory id at the batch's first step; ``ends`` ``[*E, T]``: step ``t`` ends its
    env's trajectory (done, terminated or truncated). As ``torchrl.collectors.Collector`` numbers them step by step,
    the trajectories that end at step ``t`` are followed by new ids from ``pool`` (a ``_TrajectoryPool``) in env order,
    after those of step ``t - 1``. Returns ``(ids [*E, T], ids after the last step [*E])``.
    """
    ends = ends.movedim(-1, 0)  # [T, *E]: the order in which the pool numbers the new trajectories
    new = torch.full(ends.shape, -1, dtype=first.dtype, device=first.device)
    count = int(ends.sum())
    if count:
        new[ends] = pool.get_traj_and_increment(count, device=first.device)
    steps = torch.arange(ends.shape[0], device=ends.device).view(-1, *(1,) * first.ndim)
    last_end = torch.where(ends, steps, -1).cummax(0).values  # the last step <= t that ended a trajectory, or -1
    after = torch.where(last_end >= 0, new.gather(0, last_end.clamp(min=0)), first)  # the id after step t
    return torch.cat([first.unsqueeze(0), after[:-1]]).movedim(0, -1), after[-1]


class EpisodeCollector(Collector):
    """``torchrl.collectors.Collector`` with a lean ``rollout`` for this library's batched envs (every backend's worker).

    Per step it runs only the policy and ``env.step_and_maybe_reset``, and the trajectory ids follow from the batch's
    done flags at its end (``trajectory_ids``) instead of being updated step by step; a batch holds the same
    tensors, in the same buffers, as ``Collector``'s (``tests/test_collect.py``). Settings this loop does not
    cover -- a replay buffer, random frames, an interruptor, device casts between policy, env and storage, compiled
    policies, dropped observations, no buffers or no trajectory ids -- run ``Collector.rollout`` itself.
    """

    def __repr__(self) -> str:
        """One line: Ray names a remote actor's log lines by the first line of its repr and prints the rest as output,
        and TorchRL's many-line repr (env, policy, buffers) made every Ray worker log twenty lines at its start."""
        return (f"{type(self).__name__}(env={type(self.env).__name__}[{self.env.batch_size.numel()}], "
                f"policy={type(self.policy).__name__}, frames_per_batch={self.frames_per_batch})")

    def _lean(self) -> bool:
        """Whether the settings are those the lean loop covers."""
        return (self.replay_buffer is None and self.interruptor is None and bool(self._use_buffers)
                and self.track_traj_ids and not self._should_use_random_frames()
                and not (self._cast_to_policy_device or self._cast_to_env_device or self._carrier_has_no_device)
                and self.storing_device in (None, self.env_device) and not self._compact_next_keys
                and not (self.compiled_policy or self.cudagraphed_policy)
                and list(self._carrier.get("collector").keys()) == ["traj_ids"])

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        if not self._lean():
            return super().rollout()
        if self.pre_collect_hook is not None:
            self.pre_collect_hook()
        if self.reset_at_each_iter:
            self._carrier.update(self.env.reset())
            self._start_new_trajectories()
        policy, env = self._wrapped_policy, self.env
        first = self._carrier.get(("collector", "traj_ids"))
        carrier = self._carrier.exclude("collector")  # the steps go without their trajectory ids, set at the end
        steps = []
        with set_exploration_type(self.exploration_type):
            for _ in range(self.frames_per_batch):
                policy_output = policy(carrier)
                if policy_output is not carrier:
                    carrier.update(policy_output, keys_to_update=self._policy_output_keys)
                env_output, next_carrier = env.step_and_maybe_reset(carrier)
                if env_output is not carrier:
                    carrier.set("next", env_output.get("next"))
                steps.append(carrier)
                carrier = next_carrier
        final = self._final_rollout  # the batch's buffers [*E, T]
        torch.stack(steps, final.ndim - 1, out=final.exclude("collector"))
        ids, last = trajectory_ids(first, _aggregate_end_of_traj(final.get("next"), done_keys=env.done_keys),
                                   self._traj_pool)
        final.get(("collector", "traj_ids")).copy_(ids)
        carrier.set(("collector", "traj_ids"), last)
        self._carrier = carrier
        return self._maybe_set_truncated(final)


class _WorkerProcesses(MultiSyncCollector):
    """``MultiSyncCollector`` whose worker processes leave Ctrl-C to this process, which stops them.

    A terminal's Ctrl-C sends SIGINT to its whole foreground process group, the workers included: one that it caught
    while importing torch, TorchRL and MuJoCo died with a traceback of its own, and this process, interrupted while it
    waited for them, hung at exit (``_released``). The workers are spawned with SIGINT blocked
    (``_spawned_without_sigint``) and this process owns the interrupt. While they start, a Ctrl-C terminates those
    already started, which ends TorchRL's wait for them, and raises nothing inside TorchRL, so that a worker whose
    start it interrupts is started and tracked; once TorchRL's start-up has failed (or returned), every worker is
    terminated and the KeyboardInterrupt raised. (A Ctrl-C during the first worker's start, when none is there to
    terminate, takes effect once they have started.) Later, ``shutdown`` stops them within its ``timeout`` (TorchRL's:
    a close message, terminate after 80 % of it, then kill) and holds a second Ctrl-C back until they are gone, so
    that it cannot cut the shutdown short and leave them running.
    """

    def _run_processes(self) -> None:
        try:
            with _on_sigint(self._terminate_workers), _spawned_without_sigint():
                super()._run_processes()
        except BaseException:
            self._terminate_workers()  # starting up, they read no close message
            self.shutdown(timeout=_STOP_TIMEOUT_S, raise_on_error=False)
            raise

    def _terminate_workers(self) -> None:
        for process in getattr(self, "procs", ()):
            process.terminate()

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        with _on_sigint(lambda: None):
            super().shutdown(timeout, close_env, raise_on_error)


_STOP_TIMEOUT_S = 5.0  # the shutdown of workers terminated while they started: joined, then killed after it


@contextmanager
def _spawned_without_sigint():
    """Processes spawned in the block (``multiprocessing``'s spawn start method, or its fork server) start with SIGINT
    blocked.

    For the block, ``multiprocessing.util.spawnv_passfds`` blocks SIGINT in the spawning thread while it forks and
    execs the child, which inherits the mask (as CPython's ``resource_tracker.ensure_running`` spawns its tracker); a
    Ctrl-C meanwhile reaches this process all the same. The function is the process's: a process another thread
    spawns in the block starts so too.
    """
    spawn = multiprocessing.util.spawnv_passfds

    def spawn_blocked(*args, **kwargs):
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            return spawn(*args, **kwargs)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)

    multiprocessing.util.spawnv_passfds = spawn_blocked
    try:
        yield
    finally:
        multiprocessing.util.spawnv_passfds = spawn


@contextmanager
def _on_sigint(action: Callable[[], None]):
    """Run the block with ``action()`` as what a SIGINT does, and hand a SIGINT that came to the handler it replaced
    (Python's raises KeyboardInterrupt) when the block ends, however it ends. Only the main thread handles signals;
    elsewhere, or under a handler not installed from Python, the block runs as it is."""
    previous = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None
    if previous is None:
        yield
        return
    came = []

    def handler(signum, frame):
        came.append(frame)
        action()

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if came and callable(previous):
            previous(signal.SIGINT, came[0])


class _WorkerEnv:
    """The env factory of one worker (picklable): ``env_fn()`` placed on the global slots ``offset ..`` of ``total``,
    numbering from round ``first_round``, with the run's key seed."""

    def __init__(self, env_fn: Callable, offset: int, total: int, first_round: int, seed: int):
        self.env_fn, self.offset, self.total, self.first_round, self.seed = env_fn, offset, total, first_round, seed

    def __call__(self):
        env = self.env_fn()
        env.set_seed(self.seed, static_seed=True)
        env.assign_slots(self.offset, self.total, self.first_round)
        return env


def _probe(env_fn: Callable) -> tuple:
    """``(num_envs, horizon, episode_seed, device)`` of the environments ``env_fn`` builds."""
    env = env_fn()
    try:
        return env.batch_size.numel(), env.horizon, env.episode_seed, env.device
    finally:
        env.close()


def _shared_device(policy, env_device) -> dict:
    """``{"device": env_device}`` when the policy's parameters and buffers all live on the env's device, else ``{}``.

    A TorchRL collector with no device re-casts every step's TensorDict to the env's device (and strips its device for
    the policy); with the one device they share it does neither. It copies a policy whose tensors live elsewhere onto
    that device, so the policy keeps the collector's default there."""
    tensors = [*policy.parameters(), *policy.buffers()] if isinstance(policy, nn.Module) else []
    return {"device": env_device} if tensors and all(t.device == env_device for t in tensors) else {}


def make_collector(
    env_fn: Callable,
    policy,
    episodes_per_batch: int,
    backend: str = "local",
    *,
    num_workers: int = 2,
    total_batches: int | None = None,
    seed: int | None = None,
    first_batch: int = 0,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    ray_address: str | None = None,
    ray_init_config: dict | None = None,
    **collector_kwargs,
):
    """A TorchRL collector whose batch ``t`` is the episodes ``t B .. t B + B - 1`` (``B = episodes_per_batch``), ``[B, T]``.

    ``env_fn()`` builds a fixed-horizon ``BatchedMujocoEnv`` (e.g. ``functools.partial(make_env,
    "via_point", robot="planar3", num_envs=64)``; a picklable callable for the process and Ray backends).
    Worker ``w``'s env holds the global slots ``w N .. w N + N - 1`` of ``S = workers * N`` and every env
    runs ``k = B / S`` whole episodes per batch: a batch ends with the last step of its episodes, whose done flags
    reset every env (TorchRL's reset when done), so the next batch starts at the first step of new episodes
    without a second reset (``reset_at_each_iter=False``: it would only repeat the reset); the
    frames reshape into episodes and are sorted by their number (the ``EpisodeBatch`` postproc). All
    workers share one key seed, so episode ``e`` starts and explores the same on every backend and for
    every split of ``B`` into workers and envs: with ``ExplorationType.RANDOM`` a batch equals
    ``env.rollout`` of one env with ``num_envs = B`` and the same seed, which numbers its episodes the same
    way (``tests/test_collect.py``). The policy must draw from the episode keys (``DMPPolicy``,
    ``TaskSpaceDMPPolicy`` and the step-based ``GaussianPolicy`` do, the last from each step's ``"episode_key"`` and
    ``"time"``; an ask/tell learner sets its candidates in ``CandidateSearch``).

    Backends: ``"local"`` (an ``EpisodeCollector`` in this process: it runs ``policy`` itself, so
    in-place updates are seen at once), ``"multiprocess"`` (``MultiSyncCollector`` over ``num_workers``
    ``EpisodeCollector`` processes) and ``"ray"`` (``RayCollector`` with ``num_workers`` one-CPU remote ones, on
    ``ray.init(address=ray_address, **ray_init_config)``: a local cluster by default). The policy's
    weights -- parameters and buffers, e.g. ``CandidateSearch.candidates`` -- reach the workers before
    every batch (``update_at_each_batch`` / ``update_after_each_batch``), i.e. after every learner update;
    ``collector.update_policy_weights_()`` pushes them at any other time. Worker processes start with
    ``spawn`` (each imports torch, TorchRL and MuJoCo afresh: seconds to tens of seconds, and the calling
    script needs an ``if __name__ == "__main__":`` guard) or ``forkserver``; the ``fork`` start method is
    refused: it copies only the calling thread of a process whose MuJoCo and OpenMP thread pools may hold
    locks, so a forked worker can deadlock. The worker processes leave Ctrl-C to the calling process (they start
    with SIGINT blocked: with ``spawn``, and with a ``forkserver`` that the collector's start starts): a Ctrl-C while
    they start stops them and raises KeyboardInterrupt from ``make_collector``; later, the KeyboardInterrupt is the
    caller's, and ``collector.shutdown(timeout)`` stops them within ``timeout`` seconds (TorchRL's default 10: a
    close message, terminate after 80 % of it, kill), a second Ctrl-C held back until it returns.

    Args:
        env_fn: builds one environment (``batch_size=[num_envs]``, attribute ``horizon``).
        policy: a TensorDict module writing ``"action"`` (e.g. ``DMPPolicy``).
        episodes_per_batch: ``B``, a multiple of ``workers * num_envs``.
        backend: one of ``BACKENDS``.
        num_workers: processes / remote collectors (ignored by ``"local"``).
        total_batches: number of batches to yield (``None``: endless).
        seed: the episode keys' seed of every worker's env (``None``: the seed ``env_fn``'s env has, its
            ``seed`` argument or a random one, drawn once for all workers).
        first_batch: the index ``t`` of the first batch (a resumed run's next iteration).
        exploration_type: TorchRL exploration type during collection (``DETERMINISTIC`` evaluates the mean).
        collector_kwargs: passed on to the TorchRL collector.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    workers = 1 if backend == "local" else num_workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"num_workers must be a positive int, got {num_workers!r}")
    if backend == "multiprocess" and multiprocessing.get_start_method(allow_none=True) == "fork":
        raise ValueError("backend='multiprocess': the 'fork' start method can deadlock the workers (it copies only "
                         "the calling thread of a multi-threaded process); use multiprocessing.set_start_method("
                         "'spawn', force=True) or 'forkserver'")
    if isinstance(first_batch, bool) or not isinstance(first_batch, int) or first_batch < 0:
        raise ValueError(f"first_batch must be an int >= 0, got {first_batch!r}")
    num_envs, horizon, env_seed, env_device = _probe(env_fn)
    slots = workers * num_envs
    if not isinstance(episodes_per_batch, int) or episodes_per_batch < 1 or episodes_per_batch % slots:
        raise ValueError(
            f"episodes_per_batch must be a positive multiple of workers * num_envs = {workers} * {num_envs}, "
            f"got {episodes_per_batch!r}"
        )
    if total_batches is not None and (not isinstance(total_batches, int) or total_batches < 1):
        raise ValueError(f"total_batches must be a positive int or None, got {total_batches!r}")
    first_round = first_batch * (episodes_per_batch // slots)
    env_fns = [_WorkerEnv(env_fn, w * num_envs, slots, first_round, env_seed if seed is None else seed)
               for w in range(workers)]
    frames = episodes_per_batch * horizon
    common = dict(
        frames_per_batch=frames,
        total_frames=-1 if total_batches is None else total_batches * frames,
        reset_at_each_iter=False,
        split_trajs=False,
        exploration_type=exploration_type,
        postproc=EpisodeBatch(horizon),
        **collector_kwargs,
    )
    shared = {} if "device" in collector_kwargs else _shared_device(policy, env_device)
    worker = dict(auto_register_policy_transforms=False, use_buffers=True)  # each worker's EpisodeCollector
    if backend == "local":
        return EpisodeCollector(env_fns[0], policy, **worker, **shared, **common)
    if backend == "multiprocess":
        try:
            return _WorkerProcesses(env_fns, policy, cat_results=0, update_at_each_batch=True,
                                    collector_class=EpisodeCollector, **worker, **shared, **common)
        except BaseException as error:  # Ctrl-C, or a worker failed to start (a task registered under the main guard)
            raise _released(error) from None
    _check_ray_cpus(workers, ray_address, ray_init_config)
    return _ray_collector(env_fns, policy, ray_address, ray_init_config, dict(common, **shared), worker)


def _released(error: BaseException) -> BaseException:
    """``error`` without its traceback (nor those of the exceptions it chains to), after the objects their frames
    held are collected.

    When a worker fails to start, or a Ctrl-C stops them, TorchRL's half-built ``MultiSyncCollector`` is held by the
    traceback's frames, and its weight-sync scheme's ``__del__`` puts a stop message on a multiprocessing queue. Run
    at interpreter exit, that ``put`` waits forever to start the queue's feeder thread, so a script whose collector
    failed to start never exited. Freed here, while the interpreter runs, it puts its message and returns. The
    workers' own traceback is part of TorchRL's message."""
    chained = error
    while chained is not None:
        chained.__traceback__ = None
        chained = chained.__cause__ or chained.__context__
    gc.collect()
    return error


def _check_ray_cpus(workers: int, address: str | None, init_config: dict | None) -> None:
    """Refuse more one-CPU remote collectors than the Ray cluster has CPUs: the surplus ones would wait for a CPU
    forever and the first batch never come. Known beforehand for the cluster of this process (Ray already
    initialised) and for a new local one (``ray.init``'s ``num_cpus``, by default this machine's CPUs); a cluster
    at ``address`` is not asked before the collector connects to it."""
    import ray

    if ray.is_initialized():
        cpus, where = ray.cluster_resources().get("CPU", 0), "the Ray cluster this process is connected to"
    elif address is None:
        requested = (init_config or {}).get("num_cpus")
        cpus = requested or os.cpu_count() or 1
        source = "ray_init_config num_cpus" if requested else "this machine's CPUs"
        where = f"a new local Ray cluster ({source})"
    else:
        return
    if workers > cpus:
        raise ValueError(f"num_workers: {workers} one-CPU remote collectors need {workers} CPUs, {where} has "
                         f"{cpus:g}; the others would wait for a CPU forever. Use at most {int(cpus)} workers (with "
                         f"more simulations each) or a larger cluster")


def _ray_collector(env_fns, policy, address, init_config, common, worker):
    """``RayCollector`` with one one-CPU remote ``EpisodeCollector`` (``worker``: its settings) per env factory and
    synchronous batches.

    The collector connects to the cluster at ``address`` (``None``: a new local one) unless Ray is
    already initialised in this process, and releases what it started on ``shutdown()``.
    """
    from torchrl.collectors.distributed import RayCollector

    if common["total_frames"] == -1:  # RayCollector has no endless mode: it collects while frames < total_frames
        common = dict(common, total_frames=sys.maxsize)
    collector = RayCollector(
        env_fns,
        policy,
        num_collectors=len(env_fns),
        sync=True,
        update_after_each_batch=True,
        remote_configs={"num_cpus": 1},
        collector_class=EpisodeCollector,
        collector_kwargs=worker,
        ray_init_config={"address": address, **(init_config or {})},
        **common,
    )
    collector.update_policy_weights_()  # starts the weight sync: the workers run the caller's policy from batch 1
    return collector
