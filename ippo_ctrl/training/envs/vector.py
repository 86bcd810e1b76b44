"""Vectorised envs: groups of env copies in a few processes, behind Gymnasium's ``VectorEnv`` interface.

Gymnasium's ``AsyncVectorEnv`` runs one env per process and pays a pipe round trip per env per step. On this
project's 2-core machine a round trip costs 0.02-0.3 ms, up to ten kinematic env steps (~0.02 ms each), so
``AsyncVectorEnv`` with two processes is slower than one env in one process (``benchmarks/results/env.json``).
:class:`BatchedVectorEnv` splits ``num_envs`` envs into ``num_processes`` groups: the calling process steps one
group itself while worker processes step the others.

A step travels through memory that both processes map (:class:`_SharedStep`), not through a pipe: the caller
writes a worker's rows of actions there and bumps a sequence number; the worker, which watches that number,
steps its envs, writes their observations, rewards, flags and scalar infos back into the same block and sets
its own number. Nothing is pickled and no system call is made on this path; a pipe carries only what does not
fit in arrays (the last observation and info of an episode that ended, infos that are not scalars, errors)
and the rare commands (reset, call, close). A process waiting on the other spins for ``SPIN_S``; after that
the caller naps in short steps, and a worker sleeps on its pipe until the caller rings it, so an idle worker
(while the caller trains) costs no CPU, also not to the processes it would otherwise wake and displace.

Measured against the pipe messages of the previous version, side by side (2026-12-18): kinematic obstacles
env, 32 envs, 0.89x -> 1.13x one env; physics reach env, 16 envs, 1.26x -> 1.48x. The envs of one process
also share their robot model (:func:`ippo_ctrl.training.envs.reach.shared_robot`), which keeps the data many copies
touch per step smaller.

**Batched groups.** Where a group's envs are of one class with a ``step_batch(envs, actions)`` method (the
reaching envs: :meth:`ippo_ctrl.training.envs.reach.UR5eReachEnv.step_batch`) and wear only the wrappers
``gymnasium.make`` adds (:data:`_PASS_THROUGH`), the group steps them in one call from its second step on:
a step's arithmetic (action bounds, observation layout, reward, episode ends) is done once for the group on
arrays, and only the joint motion and the distance queries run per env. The values are those of the envs' own
steps (tests/test_env_batch.py). In one process (``benchmarks/bench_env.py``, 2026-12-18) 64 kinematic envs
stepped so run at 1.4-2.0x one env's speed, 8-32 physics envs at 1.0-1.15x, where envs stepped one by one ran
at 0.7-0.9x. Other envs, or envs behind other wrappers (``TimeLimit`` from ``max_episode_steps``), are
stepped one by one.

Episodes reset in the step they end (Gymnasium's ``AutoresetMode.SAME_STEP``, as in stable-baselines3):
the returned observation is the new episode's first, ``infos["final_obs"]`` / ``infos["final_info"]`` hold
the old episode's last (masks ``infos["_final_obs"]`` / ``infos["_final_info"]``). Workers run one thread
each for OpenMP, BLAS and torch; they are daemon processes and end with :meth:`BatchedVectorEnv.close` or
with the calling process. A script that starts workers needs the ``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import multiprocessing as mp
import operator
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError, IppoCtrlError

#: Environment variables that keep numerical libraries in a worker to one thread.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
_SCALARS = (bool, int, float, np.bool_, np.float64, np.float32, np.int64, np.int32)
_SCALAR_TYPES = frozenset(_SCALARS)


class WorkerError(IppoCtrlError, RuntimeError):
    """An env in a worker process raised; the message carries the worker's traceback."""


def limit_threads() -> None:
    """One thread for OpenMP/BLAS (for libraries loaded from now on) and for torch, if it is loaded."""
    for name in THREAD_VARIABLES:
        os.environ[name] = "1"
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


@contextlib.contextmanager
def _single_threaded_environ() -> Iterator[None]:
    """Set :data:`THREAD_VARIABLES` to 1 in this process's environment for the duration, then restore."""
    saved = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    os.environ.update({name: "1" for name in THREAD_VARIABLES})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


#: How long a waiting process spins (checking the other side's sequence number, yielding the CPU now and then)
#: before it naps [s]. Waking a sleeping process costs 0.1-0.5 ms on this project's virtual machine, as much
#: as ten kinematic env steps; the other side's answer to a step usually comes sooner than this.
SPIN_S = 0.002
#: The caller's naps once its spin is over [s]: the first is ``NAP_S``, each next twice as long up to
#: ``MAX_NAP_S`` (a worker whose step takes long). A worker whose spin is over sleeps on its pipe instead, and
#: the caller wakes it: an idle worker costs nothing, also to the other processes on its core.
NAP_S = 0.0001
MAX_NAP_S = 0.002
#: How long a sleeping worker waits on its pipe before it looks at its sequence number again [s]: a safety
#: net only, every command rings it.
SLEEP_CHECK_S = 0.05


_yield = getattr(os, "sched_yield", lambda: None)


def _recv(conn: Connection, spin_s: float = SPIN_S) -> Any:
    """``conn.recv()``, polling for up to ``spin_s`` before blocking."""
    deadline = time.perf_counter() + spin_s
    while time.perf_counter() < deadline:
        if conn.poll():
            break
        _yield()
    return conn.recv()


# -- the shared step block ----------------------------------------------------------------------------------

#: Control words of a shared block: the caller's sequence number, the worker's, the command, the result flags,
#: and whether the worker sleeps on its pipe (then the caller rings it: it sends ``None``).
_SEQ, _DONE, _CMD, _FLAGS, _ASLEEP = range(5)
_CONTROL_WORDS = 5
_STEP, _PIPE = 0, 1  # _CMD: a step in the block, or a command on the pipe
_ERROR, _EXTRAS = 1, 2  # _FLAGS: the pipe holds a traceback, or the step's extras
#: Scalar info values a step's table holds per env; an env with more sends its infos over the pipe.
MAX_INFO_COLUMNS = 16


def _aligned(nbytes: int) -> int:
    return -(-nbytes // 8) * 8


class _SharedStep:
    """Views into one worker's block of shared memory: control words, actions, observations and the table.

    The table is (k, 3 + MAX_INFO_COLUMNS) float64: reward, terminated, truncated, then the group's scalar
    info values in the order of its layout. Both processes build the same views from the same ``spec``.

    Every write of a control word happens under ``lock``, a lock both processes share, and so does the read
    that a side acts on (a waiting side may look without it first). Its acquire and release order memory on
    any CPU: what one side wrote into the arrays before it moved a sequence number is there for the other
    side once it has read that number under the lock (plain loads and stores would give that on x86, not on
    ARM). Uncontended, taking it is an atomic instruction, no system call.
    """

    def __init__(self, raw: Any, spec: tuple, lock: Any) -> None:
        self.lock = lock
        k, obs_shape, obs_dtype, act_shape, act_dtype = spec
        buf = memoryview(raw).cast("B")
        offset = 0

        def take(shape: tuple[int, ...], dtype: Any) -> np.ndarray:
            nonlocal offset
            dtype = np.dtype(dtype)
            count = int(np.prod(shape))
            view = np.frombuffer(buf, dtype=dtype, count=count, offset=offset).reshape(shape)
            offset += _aligned(count * dtype.itemsize)
            return view

        self.ctrl = take((_CONTROL_WORDS,), np.int64)
        self.table = take((k, 3 + MAX_INFO_COLUMNS), np.float64)
        self.obs = take((k, *obs_shape), obs_dtype)
        self.actions = take((k, *act_shape), act_dtype)

    def get(self, index: int) -> int:
        with self.lock:
            return int(self.ctrl[index])

    def signal(self, cmd: int) -> tuple[int, bool]:
        """The caller: post command ``cmd`` under the next sequence number; returns it and whether the worker
        sleeps on its pipe (then it needs a ring)."""
        with self.lock:
            ctrl = self.ctrl
            ctrl[_CMD] = cmd
            seq = int(ctrl[_SEQ]) + 1
            ctrl[_SEQ] = seq
            return seq, bool(ctrl[_ASLEEP])

    def finish(self, seq: int, flags: int) -> None:
        """The worker: command ``seq`` is done, with result ``flags``."""
        with self.lock:
            self.ctrl[_FLAGS] = flags
            self.ctrl[_DONE] = seq

    def sleep(self, asleep: bool) -> int:
        """The worker: say whether it sleeps on its pipe; returns the caller's sequence number, read in the same
        step (so a command posted before cannot be missed, and one posted after sees the flag)."""
        with self.lock:
            self.ctrl[_ASLEEP] = int(asleep)
            return int(self.ctrl[_SEQ])

    @staticmethod
    def nbytes(spec: tuple) -> int:
        k, obs_shape, obs_dtype, act_shape, act_dtype = spec
        sizes = [
            (_CONTROL_WORDS, np.int64),
            (k * (3 + MAX_INFO_COLUMNS), np.float64),
            (k * int(np.prod(obs_shape)), obs_dtype),
            (k * int(np.prod(act_shape)), act_dtype),
        ]
        return sum(_aligned(count * np.dtype(dtype).itemsize) for count, dtype in sizes)


def _spin(shared: _SharedStep, index: int, old: int) -> int:
    """Control word ``index`` once it differs from ``old``, or ``old`` after ``SPIN_S`` of looking (yielding
    the CPU every 50 looks). It looks without the lock and reads the new value again under it, which orders
    what comes after (the other side moved the word under the lock, after writing its arrays)."""
    deadline = time.perf_counter() + SPIN_S
    ctrl = shared.ctrl
    while True:
        for _ in range(50):
            if ctrl[index] != old:
                return shared.get(index)
        if time.perf_counter() >= deadline:
            return old
        _yield()


def _await_change(shared: _SharedStep, index: int, old: int, check: Callable[[], bool] | None = None) -> int:
    """Wait until control word ``index`` differs from ``old`` and return it: spin for ``SPIN_S``, then nap,
    calling ``check()`` after each nap (it returns True to stop waiting; then the old value comes back)."""
    value = _spin(shared, index, old)
    if value != old:
        return value
    nap = NAP_S
    while True:
        time.sleep(nap)
        nap = min(2.0 * nap, MAX_NAP_S)
        if shared.ctrl[index] != old:
            return shared.get(index)
        if check is not None and check():
            return old


def _await_command(shared: _SharedStep, seq: int, conn: Connection) -> tuple[int, Any]:
    """The worker's wait for the caller's next sequence number after ``seq``: spin for ``SPIN_S``, then sleep
    on the pipe. Handshake: the worker sets ``_ASLEEP`` and reads the number in one step under the shared
    lock; the caller sets the number and reads ``_ASLEEP`` in one step, and rings if it was set. A bell
    that arrives after the worker already woke stays in the pipe and is read here the next time (or skipped
    by the command reader). Returns the new number and a command already read from the pipe, if any (never
    expected before the number moves, but not lost if it comes). EOFError: the caller is gone."""
    value = _spin(shared, _SEQ, seq)
    if value != seq:
        return value, None
    value = shared.sleep(True)
    try:
        while True:
            if value != seq:
                return value, None
            if conn.poll(SLEEP_CHECK_S):
                value = shared.get(_SEQ)
                if value != seq:
                    return value, None
                message = conn.recv()  # a bell from an earlier wake (or EOFError)
                if message is not None:
                    return shared.get(_SEQ), message
            value = shared.get(_SEQ)
    finally:
        shared.sleep(False)


# -- infos ------------------------------------------------------------------------------------------------------


def stack_infos(infos: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Gymnasium's vector form of per-env infos: ``key -> array over envs`` plus a ``_key`` presence mask."""
    out: dict[str, Any] = {}
    n = len(infos)
    keys = list(dict.fromkeys(key for info in infos for key in info))
    for key in keys:
        mask = np.array([key in info for info in infos], dtype=bool)
        present = [(i, info[key]) for i, info in enumerate(infos) if key in info]
        sample = present[0][1]
        if isinstance(sample, dict):
            out[key] = stack_infos([info.get(key, {}) if isinstance(info.get(key), dict) else {} for info in infos])
        else:
            scalar = isinstance(sample, _SCALARS)
            array = np.zeros(n, dtype=np.asarray(sample).dtype) if scalar else np.full(n, None, dtype=object)
            for i, value in present:
                array[i] = value
            out[key] = array
        out[f"_{key}"] = mask
    return out


def _concatenate_infos(parts: Sequence[dict[str, Any]], sizes: Sequence[int]) -> dict[str, Any]:
    """Join the vector infos of consecutive groups of envs (sizes ``sizes``) into one."""
    out: dict[str, Any] = {}
    keys = list(dict.fromkeys(key for part in parts for key in part if not key.startswith("_")))
    for key in keys:
        sample = next(part[key] for part in parts if key in part)
        if isinstance(sample, dict):
            out[key] = _concatenate_infos([part.get(key, {}) for part in parts], sizes)
        else:
            fill = None if sample.dtype == object else 0
            out[key] = np.concatenate(
                [
                    part.get(key, np.full(size, fill, dtype=sample.dtype))
                    for part, size in zip(parts, sizes, strict=True)
                ]
            )
        out[f"_{key}"] = np.concatenate(
            [part.get(f"_{key}", np.zeros(size, dtype=bool)) for part, size in zip(parts, sizes, strict=True)]
        )
    return out


def _scatter_infos(infos: Sequence[dict[str, Any]], indices: Sequence[int], n: int) -> dict[str, Any]:
    """:func:`stack_infos` over ``n`` envs of which only those at ``indices`` have an info (``infos``, in
    that order): the others get zeros (None for objects) and a False mask."""
    return _scatter(stack_infos(infos), np.asarray(indices, dtype=np.intp), n)


def _scatter(stacked: dict[str, Any], where: np.ndarray, n: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in stacked.items():
        if isinstance(value, dict):
            out[key] = _scatter(value, where, n)
            continue
        full = np.full(n, None, dtype=object) if value.dtype == object else np.zeros(n, dtype=value.dtype)
        full[where] = value
        out[key] = full
    return out


#: A group's info layout: (key, dtype) of each scalar info value, in table column order.
Layout = tuple[tuple[str, str], ...]


class _GroupResult(NamedTuple):
    """What a group's step leaves outside the table: its ``layout`` (None when the infos are not all scalars
    with the same keys; then ``infos`` holds its vector infos) and ``finals``, which maps an env's index in
    the group to the last observation and info of the episode that ended there."""

    layout: Layout | None
    infos: dict[str, Any] | None
    finals: dict[int, tuple[Any, dict[str, Any]]]


def _values_getter(keys: tuple[str, ...]) -> Callable[[dict[str, Any]], tuple[Any, ...]]:
    """A function that reads ``keys`` from a dict into a tuple, in that order (KeyError where one is missing)."""
    if len(keys) >= 2:
        return operator.itemgetter(*keys)
    if keys:
        key = keys[0]
        return lambda info: (info[key],)
    return lambda info: ()


class _EnvGroup:
    """Envs stepped one after another in one process, with same-step autoreset."""

    def __init__(self, env_id: str, env_kwargs: dict[str, Any], count: int) -> None:
        import ippo_ctrl  # noqa: F401  (registers the ids in a fresh process)

        self.envs = [gym.make(env_id, **env_kwargs) for _ in range(count)]
        self._layout: Layout | None = None
        self._getter: Callable[[dict[str, Any]], tuple[Any, ...]] | None = None  # an info's values, layout order
        self._batch: Any = _UNDECIDED  # the envs' batched step (see _batch_stepper), None, or not yet known

    def reset(self, seeds: Sequence[int | None], options: dict[str, Any] | None) -> tuple[np.ndarray, dict]:
        results = [env.reset(seed=s, options=options) for env, s in zip(self.envs, seeds, strict=True)]
        return np.stack([r[0] for r in results]), stack_infos([r[1] for r in results])

    def step_into(self, actions: np.ndarray, obs_out: np.ndarray, table_out: np.ndarray) -> _GroupResult:
        """Step env ``i`` with ``actions[i]``; its observation goes to ``obs_out[i]``, its reward, flags and
        scalar infos to ``table_out[i]``.

        The hot path: while every info holds the keys of the group's layout (read in the layout's order, so
        the order an env wrote them in does not matter) and only scalars, each row is built as the env
        answers and the types are checked once for the whole table."""
        if self._batch is not None and self._batch is not _UNDECIDED:
            return self._step_batched(actions, obs_out, table_out)
        if self._batch is _UNDECIDED:  # after this first step the wrappers' checks have run
            self._batch = _batch_stepper(self.envs)
        getter, m = self._getter, len(self._layout or ())
        packed = getter is not None
        obs, rows, infos = [], [], []
        finals: dict[int, tuple[Any, dict[str, Any]]] = {}
        for i, env in enumerate(self.envs):
            o, r, te, tr, info = env.step(actions[i])
            if te or tr:
                finals[i] = (o, info)
                o, info = env.reset()
            obs.append(o)
            infos.append(info)
            if packed:
                if len(info) == m:
                    try:
                        rows.append((r, te, tr, *getter(info)))
                        continue
                    except KeyError:
                        pass
                packed = False
            rows.append((r, te, tr))
        obs_out[:] = obs
        if packed and _SCALAR_TYPES.issuperset(map(type, itertools.chain.from_iterable(rows))):
            table_out[:, : 3 + m] = rows
            return _GroupResult(self._layout, None, finals)
        layout = self._scalar_layout(infos)  # the first step, or the infos changed
        if layout is None:
            table_out[:, :3] = [row[:3] for row in rows]
            return _GroupResult(None, stack_infos(infos), finals)
        getter = self._getter
        table_out[:, : 3 + len(layout)] = [(*row[:3], *getter(info)) for row, info in zip(rows, infos, strict=True)]
        return _GroupResult(layout, None, finals)

    def _step_batched(self, actions: np.ndarray, obs_out: np.ndarray, table_out: np.ndarray) -> _GroupResult:
        """:meth:`step_into` through the envs' own batched step: their arrays go to the table as they are."""
        out = self._batch(actions)
        infos = out.infos
        layout = _array_layout(infos, len(self.envs))
        obs_out[:] = out.obs
        table_out[:, 0] = out.reward
        table_out[:, 1] = out.terminated
        table_out[:, 2] = out.truncated
        if layout is not None:
            for j, values in enumerate(infos.values()):
                table_out[:, 3 + j] = values
        finals: dict[int, tuple[Any, dict[str, Any]]] = {}
        resets: dict[int, dict[str, Any]] = {}
        for i in np.flatnonzero(out.terminated | out.truncated).tolist():
            finals[i] = (out.obs[i].copy(), {key: values[i].item() for key, values in infos.items()})
            obs_out[i], resets[i] = self.envs[i].reset()
        keys = tuple(infos)
        if layout is not None and all(tuple(info) == keys for info in resets.values()):
            for i, info in resets.items():
                table_out[i, 3 : 3 + len(keys)] = [info[key] for key in keys]
            return _GroupResult(layout, None, finals)
        each = [{key: values[i].item() for key, values in infos.items()} for i in range(len(self.envs))]
        for i, info in resets.items():
            each[i] = info
        return _GroupResult(None, stack_infos(each), finals)

    def _scalar_layout(self, infos: Sequence[dict[str, Any]]) -> Layout | None:
        """The table layout of these infos (and the getter of its values), or None unless every one holds
        the same keys, all scalars (at most ``MAX_INFO_COLUMNS``)."""
        first = infos[0]
        keys = tuple(first)
        self._layout, self._getter = None, None
        if len(keys) > MAX_INFO_COLUMNS:
            return None
        for info in infos:
            if info.keys() != first.keys() or not _SCALAR_TYPES.issuperset(map(type, info.values())):
                return None
        self._layout = tuple((k, np.asarray(v).dtype.str) for k, v in first.items())
        self._getter = _values_getter(keys)
        return self._layout

    def call(self, name: str, args: tuple, kwargs: dict[str, Any]) -> list[Any]:
        out = []
        for env in self.envs:
            attr = getattr(env.unwrapped, name)
            out.append(attr(*args, **kwargs) if callable(attr) else attr)
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()


#: Wrappers that ``gymnasium.make`` adds and that pass a step through unchanged once the env has been reset
#: and stepped through them (they check the order of calls and the first step's output).
_PASS_THROUGH = (gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker)
_UNDECIDED = object()


def _batch_stepper(envs: Sequence[gym.Env]) -> Callable[[np.ndarray], Any] | None:
    """The envs' batched step, ``actions -> result``, where the envs are of one class with a
    ``step_batch(envs, actions)`` method (as :meth:`ippo_ctrl.training.envs.reach.UR5eReachEnv.step_batch`) and wear
    only :data:`_PASS_THROUGH` wrappers; else None (the group steps them one by one).

    ``step_batch`` returns an object with ``obs`` (n, ...), ``reward``, ``terminated``, ``truncated`` (n,)
    and ``infos`` (a dict of arrays of shape (n,)), the same values as the envs' own steps."""
    raw = []
    for env in envs:
        while isinstance(env, gym.Wrapper):
            if type(env) not in _PASS_THROUGH:
                return None
            env = env.env
        raw.append(env)
    cls = type(raw[0])
    step_batch = getattr(cls, "step_batch", None)
    if not callable(step_batch) or any(type(env) is not cls for env in raw):
        return None
    return functools.partial(step_batch, raw)


def _array_layout(infos: dict[str, Any], n: int) -> Layout | None:
    """The table layout of a batched step's info arrays, or None unless they fit the table (at most
    ``MAX_INFO_COLUMNS`` arrays of shape (n,) of bools or numbers)."""
    if len(infos) > MAX_INFO_COLUMNS:
        return None
    layout = []
    for key, values in infos.items():
        if not (isinstance(values, np.ndarray) and values.shape == (n,) and values.dtype.kind in "biuf"):
            return None
        layout.append((key, values.dtype.str))
    return tuple(layout)


def _serve_step(group: _EnvGroup, shared: _SharedStep, conn: Connection, sent: list[Layout | None]) -> int:
    """One step of the worker's group through the shared block; extras and errors go over the pipe. Returns
    the result flags."""
    try:
        result = group.step_into(shared.actions, shared.obs, shared.table)
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return _ERROR
    if result.layout is not None and result.layout == sent[0] and not result.finals:
        return 0
    sent[0] = result.layout
    conn.send(("ok", result))
    return _EXTRAS


def _worker(
    conn: Connection, env_id: str, env_kwargs: dict[str, Any], count: int, raw: Any, spec: tuple, lock: Any
) -> None:
    limit_threads()
    group = None
    try:
        group = _EnvGroup(env_id, env_kwargs, count)
        shared = _SharedStep(raw, spec, lock)
        seq = shared.get(_SEQ)  # before "ok": the caller's first command comes right after it
        conn.send(("ok", None))
        sent: list[Layout | None] = [None]  # the layout the caller last received
        while True:
            new, message = _await_command(shared, seq, conn)
            if message is None and shared.get(_CMD) == _STEP:
                flags = _serve_step(group, shared, conn, sent)
                seq = new
                shared.finish(seq, flags)
                continue
            while message is None:  # a command (after any bells), or EOFError: the caller is gone
                message = conn.recv()
            cmd, payload = message
            seq = shared.get(_SEQ)
            try:
                if cmd == "reset":
                    result: Any = group.reset(*payload)
                elif cmd == "call":
                    result = group.call(*payload)
                elif cmd == "close":
                    group.close()
                    shared.finish(seq, 0)
                    conn.send(("ok", None))
                    return
                else:
                    raise ValueError(f"unknown command {cmd!r}")
            except Exception:
                shared.finish(seq, _ERROR)
                conn.send(("error", traceback.format_exc()))
                continue
            shared.finish(seq, 0)
            conn.send(("ok", result))
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception:
        with contextlib.suppress(OSError):
            conn.send(("error", traceback.format_exc()))
    finally:
        if group is not None:
            group.close()
        conn.close()


# -- the vector env ---------------------------------------------------------------------------------------------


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
            share was fastest: 28 or fewer here gave 1.04x one env or less, against 1.15x.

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
        self._shared: list[_SharedStep] = []
        self._layouts: list[Layout | None] = []  # each worker's last layout
        kwargs = dict(env_kwargs or {})
        self._local = _EnvGroup(env_id, kwargs, local_envs)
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
            with _single_threaded_environ():  # a spawned worker (or the forkserver) starts with these set
                for k in sizes[1:]:
                    spec = (k, self._obs_shape, self._obs_dtype.str, self._act_shape, act_dtype.str)
                    raw, lock = ctx.RawArray("b", _SharedStep.nbytes(spec)), ctx.Lock()
                    parent, child = ctx.Pipe()
                    args = (child, env_id, kwargs, k, raw, spec, lock)
                    proc = ctx.Process(target=_worker, args=args, daemon=True)
                    proc.start()
                    child.close()
                    self._conns.append(parent)
                    self._procs.append(proc)
                    self._shared.append(_SharedStep(raw, spec, lock))
                    self._layouts.append(None)
            self._gather()
        except Exception:
            self.close()
            raise

    # -- messaging --------------------------------------------------------------------------------------------

    @staticmethod
    def _receive(conn: Connection) -> Any:
        try:
            status, payload = _recv(conn)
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
            self._signal(w, _PIPE)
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

    def _await_step(self, w: int, seq: int) -> _GroupResult:
        """Wait for worker ``w`` to finish step ``seq``; its result (extras from the pipe where it sent any), or
        :class:`WorkerError`."""
        shared, proc = self._shared[w], self._procs[w]
        done = shared.get(_DONE)
        while done != seq:
            seen = _await_change(shared, _DONE, done, lambda: proc.exitcode is not None)
            if seen == done:
                raise WorkerError(f"a worker process ended unexpectedly (exit code {proc.exitcode})")
            done = seen
        flags = shared.get(_FLAGS)
        if flags == _ERROR:
            raise WorkerError(f"an env in a worker raised:\n{self._conns[w].recv()[1]}")
        if flags == _EXTRAS:
            result: _GroupResult = self._conns[w].recv()[1]
            self._layouts[w] = result.layout
            return result
        return _GroupResult(self._layouts[w], None, {})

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
        return obs, _concatenate_infos([part[1] for part in parts], self._sizes)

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
            seqs.append(self._signal(w, _STEP))
        obs = np.empty((n, *self._obs_shape), dtype=self._obs_dtype)
        table = np.empty((n, 3 + MAX_INFO_COLUMNS))
        parts: list[_GroupResult] = []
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
            infos = _group_infos(parts[0], table)  # one layout: the whole table at once
        else:
            infos = _concatenate_infos(
                [_group_infos(p, table[rows]) for p, rows in zip(parts, groups, strict=True)], self._sizes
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
            infos["final_info"] = _scatter_infos([finals[i][1] for i in where], where, n)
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
                self._signal(w, _PIPE)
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


def _group_infos(part: _GroupResult, table: np.ndarray) -> dict[str, Any]:
    """A group's vector infos, from its rows of the table or as sent."""
    if part.layout is None:
        return part.infos or {}
    n = table.shape[0]
    infos: dict[str, Any] = {}
    for j, (key, dtype) in enumerate(part.layout, start=3):
        infos[key] = table[:, j].astype(dtype)
        infos[f"_{key}"] = np.ones(n, dtype=bool)
    return infos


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
