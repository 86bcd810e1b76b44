"""Vectorised envs: groups of env copies in a few processes, behind Gymnasium's ``VectorEnv`` interface.

Gymnasium's ``AsyncVectorEnv`` runs one env per process and pays a pipe round trip per env per step. On this
project's 2-core machine a round trip costs 0.02-0.3 ms, up to ten kinematic env steps, so ``AsyncVectorEnv``
with two processes is slower than one env in one process (``benchmarks/results/env.json``).
:class:`BatchedVectorEnv` splits ``num_envs`` envs into ``num_processes`` groups: the calling process steps one
group itself while worker processes step the others. Its parts:

* :mod:`ippo_ctrl.training.envs.shared_step`: a step travels through memory that both processes map, not
  through a pipe;
* :mod:`ippo_ctrl.training.envs.group`: each process steps its group of envs, the reaching envs in one
  batched call (:meth:`ippo_ctrl.training.envs.reach.UR5eReachEnv.step_batch`);
* :mod:`ippo_ctrl.training.envs.worker`: the worker processes;
* :mod:`ippo_ctrl.training.envs.infos`: the infos in Gymnasium's vector form.

The envs of one process also share their robot model (:func:`ippo_ctrl.training.envs.reach.shared_robot`),
which keeps the data many copies touch per step smaller.

Episodes reset in the step they end (Gymnasium's ``AutoresetMode.SAME_STEP``, as in stable-baselines3):
the returned observation is the new episode's first, ``infos["final_obs"]`` / ``infos["final_info"]`` hold
the old episode's last (masks ``infos["_final_obs"]`` / ``infos["_final_info"]``). Workers run one thread
each for OpenMP, BLAS and torch; they are daemon processes and end with :meth:`BatchedVectorEnv.close` or
with the calling process. A script that starts workers needs the ``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing as mp
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError, IppoCtrlError
from ippo_ctrl.training.envs.group import EnvGroup, GroupResult, Layout, group_infos
from ippo_ctrl.training.envs.infos import concatenate_infos, scatter_infos, stack_infos
from ippo_ctrl.training.envs.shared_step import (
    DONE,
    ERROR,
    EXTRAS,
    FLAGS,
    MAX_INFO_COLUMNS,
    PIPE,
    STEP,
    SharedStep,
    await_change,
    recv,
)
from ippo_ctrl.training.envs.worker import THREAD_VARIABLES, WorkerError, limit_threads, single_threaded_environ, worker

__all__ = [
    "THREAD_VARIABLES",
    "BatchedVectorEnv",
    "WorkerError",
    "limit_threads",
    "make_vector_env",
    "stack_infos",
]


class BatchedVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of a registered env in ``num_processes`` processes, this one included.

    Args:
        env_id: A registered id, e.g. ``"ippo_ctrl/UR5eReach-v0"``.
        num_envs: Number of envs, at least ``num_processes``.
        num_processes: Processes that step envs: this one plus ``num_processes - 1`` workers. Use the number
            of cores; 1 steps every env here.
        env_kwargs: Keyword arguments for ``gymnasium.make(env_id, ...)``.
        context: Multiprocessing start method. ``"forkserver"`` (the default where available) starts workers
            from a clean process, which stays safe when this one already runs torch threads.
        local_envs: Envs stepped in this process (default: an equal share, ``num_envs // num_processes``);
            the workers split the rest evenly. This process also does the caller's work between steps (a
            policy's forward pass, the vector step's own bookkeeping); where that is large, a smaller share
            here keeps the workers from waiting on it. In bench_env's bare loop (64 kinematic envs) an equal
            share is the fastest.

    The envs are numbered by group: this process's first, then each worker's.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        num_processes: int = 2,
        env_kwargs: dict[str, Any] | None = None,
        context: str | None = None,
        local_envs: int | None = None,
    ) -> None:
        if not (isinstance(num_processes, int) and num_processes >= 1):
            raise ConfigurationError(f"num_processes must be an int >= 1. Got: {num_processes!r}")
        if not (isinstance(num_envs, int) and num_envs >= num_processes):
            raise ConfigurationError(f"num_envs must be an int >= num_processes ({num_processes}). Got: {num_envs!r}")
        workers = num_processes - 1
        if local_envs is None:
            local_envs = num_envs // num_processes
        if not (isinstance(local_envs, int) and 1 <= local_envs <= num_envs - workers) or (
            workers == 0 and local_envs != num_envs
        ):
            raise ConfigurationError(
                f"local_envs must be an int from 1 to num_envs - (num_processes - 1) = {num_envs - workers} "
                f"(num_envs with one process). Got: {local_envs!r}"
            )
        methods = mp.get_all_start_methods()
        if context is None:
            context = "forkserver" if "forkserver" in methods else "spawn"
        elif context not in methods:
            raise ConfigurationError(f"unknown start method {context!r}. Expected one of: {', '.join(methods)}")
        self.num_envs = num_envs
        self.num_processes = num_processes
        rest = num_envs - local_envs
        sizes = [local_envs] + [rest // workers + (w < rest % workers) for w in range(workers)]
        starts = list(itertools.accumulate(sizes, initial=0))
        self._rows = [slice(a, b) for a, b in itertools.pairwise(starts)]  # each group's, this process's first
        self._sizes = sizes
        self._closed = False
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        self._shared: list[SharedStep] = []
        self._layouts: list[Layout | None] = []  # each worker's last layout
        kwargs = dict(env_kwargs or {})
        self._local = EnvGroup(env_id, kwargs, local_envs)
        env = self._local.envs[0]
        self.single_observation_space = env.observation_space
        self.single_action_space = env.action_space
        self.observation_space = batch_space(env.observation_space, num_envs)
        self.action_space = batch_space(env.action_space, num_envs)
        self.metadata = {**env.metadata, "autoreset_mode": AutoresetMode.SAME_STEP}
        self.spec = env.spec
        self.render_mode = None
        self._obs_shape = tuple(env.observation_space.shape or ())
        self._obs_dtype = np.dtype(env.observation_space.dtype or np.float32)
        self._act_shape = tuple(env.action_space.shape or ())
        act_dtype = np.dtype(env.action_space.dtype or np.float64)
        # float actions travel as float64, so a worker's envs get the values this process's envs get
        act_dtype = np.dtype(np.float64) if act_dtype.kind == "f" else act_dtype
        ctx = mp.get_context(context)
        try:
            with single_threaded_environ():  # a spawned worker (or the forkserver) starts with these set
                for k in sizes[1:]:
                    spec = (k, self._obs_shape, self._obs_dtype.str, self._act_shape, act_dtype.str)
                    raw, lock = ctx.RawArray("b", SharedStep.nbytes(spec)), ctx.Lock()
                    parent, child = ctx.Pipe()
                    args = (child, env_id, kwargs, k, raw, spec, lock)
                    proc = ctx.Process(target=worker, args=args, daemon=True)
                    proc.start()
                    child.close()
                    self._conns.append(parent)
                    self._procs.append(proc)
                    self._shared.append(SharedStep(raw, spec, lock))
                    self._layouts.append(None)
            self._gather()
        except Exception:
            self.close()
            raise

    # -- messaging --------------------------------------------------------------------------------------------

    @staticmethod
    def _receive(conn: Connection) -> Any:
        try:
            status, payload = recv(conn)
        except EOFError as exc:
            raise WorkerError("a worker process ended unexpectedly") from exc
        if status == "error":
            raise WorkerError(f"an env in a worker raised:\n{payload}")
        return payload

    def _gather(self) -> list[Any]:
        """Every worker's answer, in order; read them all, even after an error, to keep the pipes in step."""
        results, error = [], None
        for conn in self._conns:
            try:
                results.append(self._receive(conn))
            except WorkerError as exc:
                error = error or exc
        if error is not None:
            raise error
        return results

    def _signal(self, w: int, cmd: int) -> int:
        """Bump worker ``w``'s sequence number with command ``cmd``; returns the new number."""
        seq, asleep = self._shared[w].signal(cmd)
        if asleep:
            with contextlib.suppress(OSError):  # a worker that is gone is reported by whoever waits for it
                self._conns[w].send(None)  # ring
        return seq

    def _run(self, cmd: str, payloads: Sequence[Any], local: Any) -> list[Any]:
        """Send ``payloads[w]`` to worker ``w``, run ``local()`` here meanwhile, then collect: [local, *workers]."""
        if self._closed:
            raise IppoCtrlError("this vector env is closed")
        for w, (conn, payload) in enumerate(zip(self._conns, payloads, strict=True)):
            self._signal(w, PIPE)
            try:
                conn.send((cmd, payload))
            except OSError as exc:
                raise WorkerError("a worker process ended unexpectedly") from exc
        try:
            mine = local()
        except Exception:
            with contextlib.suppress(WorkerError):
                self._gather()
            raise
        return [mine, *self._gather()]

    def _await_step(self, w: int, seq: int) -> GroupResult:
        """Wait for worker ``w`` to finish step ``seq``; its result (extras from the pipe where it sent any), or
        :class:`WorkerError`."""
        shared, proc = self._shared[w], self._procs[w]
        done = shared.get(DONE)
        while done != seq:
            seen = await_change(shared, DONE, done, lambda: proc.exitcode is not None)
            if seen == done:
                raise WorkerError(f"a worker process ended unexpectedly (exit code {proc.exitcode})")
            done = seen
        flags = shared.get(FLAGS)
        if flags == ERROR:
            raise WorkerError(f"an env in a worker raised:\n{self._conns[w].recv()[1]}")
        if flags == EXTRAS:
            result: GroupResult = self._conns[w].recv()[1]
            self._layouts[w] = result.layout
            return result
        return GroupResult(self._layouts[w], None, {})

    # -- Gymnasium VectorEnv API ------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env; an int ``seed`` seeds env ``i`` with ``seed + i``."""
        if seed is None or isinstance(seed, int):
            seeds: list[int | None] = [None if seed is None else seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ConfigurationError(f"seed must hold {self.num_envs} values. Got: {len(seeds)}")
        chunks = [seeds[rows] for rows in self._rows]
        parts = self._run(
            "reset", [(chunk, options) for chunk in chunks[1:]], lambda: self._local.reset(chunks[0], options)
        )
        obs = np.concatenate([part[0] for part in parts])
        return obs, concatenate_infos([part[1] for part in parts], self._sizes)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every env with its row of ``actions`` (shape (num_envs, *action shape))."""
        if self._closed:
            raise IppoCtrlError("this vector env is closed")
        actions = np.asarray(actions)
        expected = (self.num_envs, *self._act_shape)
        if actions.shape != expected:
            raise InvalidInputError(f"actions must have shape {expected}. Got: {actions.shape}")
        n, groups = self.num_envs, self._rows
        seqs = []
        for w, shared in enumerate(self._shared):
            shared.actions[...] = actions[groups[w + 1]]
            seqs.append(self._signal(w, STEP))
        obs = np.empty((n, *self._obs_shape), dtype=self._obs_dtype)
        table = np.empty((n, 3 + MAX_INFO_COLUMNS))
        parts: list[GroupResult] = []
        error: Exception | None = None
        try:
            rows = groups[0]
            parts.append(self._local.step_into(actions[rows], obs[rows], table[rows]))
        except Exception as exc:
            error = exc
        for w, shared in enumerate(self._shared):
            try:
                parts.append(self._await_step(w, seqs[w]))
            except WorkerError as exc:
                error = error or exc
                continue
            rows = groups[w + 1]
            obs[rows] = shared.obs
            table[rows] = shared.table
        if error is not None:
            raise error
        layout = parts[0].layout
        if layout is not None and all(p.layout == layout for p in parts):
            infos = group_infos(parts[0], table)  # one layout: the whole table at once
        else:
            infos = concatenate_infos(
                [group_infos(p, table[rows]) for p, rows in zip(parts, groups, strict=True)], self._sizes
            )
        finals = {rows.start + i: value for p, rows in zip(parts, groups, strict=True) for i, value in p.finals.items()}
        if finals:
            where = sorted(finals)
            mask = np.zeros(n, dtype=bool)
            mask[where] = True
            final_obs = np.full(n, None, dtype=object)
            for i in where:
                final_obs[i] = finals[i][0]
            infos["final_obs"], infos["_final_obs"] = final_obs, mask
            infos["final_info"] = scatter_infos([finals[i][1] for i in where], where, n)
            infos["_final_info"] = mask.copy()
        return obs, table[:, 0].copy(), table[:, 1] != 0, table[:, 2] != 0, infos

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call method ``name`` (or read attribute ``name``) of every unwrapped env, in env order."""
        payload = (name, args, kwargs)
        parts = self._run("call", [payload] * len(self._conns), lambda: self._local.call(*payload))
        return tuple(value for part in parts for value in part)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """Attribute ``name`` of every unwrapped env, in env order."""
        return self.call(name)

    def close_extras(self, **kwargs: Any) -> None:
        """Stop the workers and close the local envs (called by :meth:`close`)."""
        if self._closed:
            return
        self._closed = True
        for w, conn in enumerate(self._conns):
            with contextlib.suppress(BrokenPipeError, EOFError, OSError):
                self._signal(w, PIPE)
                conn.send(("close", None))
                if conn.poll(5.0):
                    conn.recv()
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=1)
        for conn in self._conns:
            conn.close()
        self._conns, self._procs, self._shared = [], [], []
        local = getattr(self, "_local", None)
        if local is not None:
            local.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            with contextlib.suppress(Exception):
                self.close_extras()


def make_vector_env(
    env_id: str,
    num_envs: int = 8,
    num_processes: int = 2,
    context: str | None = None,
    local_envs: int | None = None,
    **env_kwargs: Any,
) -> BatchedVectorEnv:
    """``num_envs`` copies of ``env_id`` made with ``env_kwargs``, stepped in ``num_processes`` processes
    (this one included, ``local_envs`` of them here; see :class:`BatchedVectorEnv`)."""
    return BatchedVectorEnv(env_id, num_envs, num_processes, env_kwargs, context, local_envs)
