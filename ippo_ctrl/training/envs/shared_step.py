"""The shared memory that carries a vector env's step between the calling process and one worker.

The caller writes a worker's rows of actions into the block and bumps a sequence number; the worker, which
watches that number, steps its envs, writes their observations, rewards, flags and scalar infos back into the
same block and sets its own number. Nothing is pickled and no system call is made on this path; a pipe carries
only what does not fit in arrays (the last observation and info of an episode that ended, infos that are not
scalars, errors) and the rare commands (reset, call, close).

A process waiting on the other spins for :data:`SPIN_S`; after that the caller naps in short steps, and a worker
sleeps on its pipe until the caller rings it, so an idle worker (while the caller trains) costs no CPU, also not
to the processes it would otherwise wake and displace.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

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


def recv(conn: Connection, spin_s: float = SPIN_S) -> Any:
    """``conn.recv()``, polling for up to ``spin_s`` before blocking."""
    deadline = time.perf_counter() + spin_s
    while time.perf_counter() < deadline:
        if conn.poll():
            break
        _yield()
    return conn.recv()


#: Control words of a shared block: the caller's sequence number, the worker's, the command, the result flags,
#: and whether the worker sleeps on its pipe (then the caller rings it: it sends ``None``).
SEQ, DONE, CMD, FLAGS, ASLEEP = range(5)
CONTROL_WORDS = 5
STEP, PIPE = 0, 1  # CMD: a step in the block, or a command on the pipe
ERROR, EXTRAS = 1, 2  # FLAGS: the pipe holds a traceback, or the step's extras
#: Scalar info values a step's table holds per env; an env with more sends its infos over the pipe.
MAX_INFO_COLUMNS = 16


def _aligned(nbytes: int) -> int:
    return -(-nbytes // 8) * 8


class SharedStep:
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

        self.ctrl = take((CONTROL_WORDS,), np.int64)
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
            ctrl[CMD] = cmd
            seq = int(ctrl[SEQ]) + 1
            ctrl[SEQ] = seq
            return seq, bool(ctrl[ASLEEP])

    def finish(self, seq: int, flags: int) -> None:
        """The worker: command ``seq`` is done, with result ``flags``."""
        with self.lock:
            self.ctrl[FLAGS] = flags
            self.ctrl[DONE] = seq

    def sleep(self, asleep: bool) -> int:
        """The worker: say whether it sleeps on its pipe; returns the caller's sequence number, read in the same
        step (so a command posted before cannot be missed, and one posted after sees the flag)."""
        with self.lock:
            self.ctrl[ASLEEP] = int(asleep)
            return int(self.ctrl[SEQ])

    @staticmethod
    def nbytes(spec: tuple) -> int:
        k, obs_shape, obs_dtype, act_shape, act_dtype = spec
        sizes = [
            (CONTROL_WORDS, np.int64),
            (k * (3 + MAX_INFO_COLUMNS), np.float64),
            (k * int(np.prod(obs_shape)), obs_dtype),
            (k * int(np.prod(act_shape)), act_dtype),
        ]
        return sum(_aligned(count * np.dtype(dtype).itemsize) for count, dtype in sizes)


def spin(shared: SharedStep, index: int, old: int) -> int:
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


def await_change(shared: SharedStep, index: int, old: int, check: Callable[[], bool] | None = None) -> int:
    """Wait until control word ``index`` differs from ``old`` and return it: spin for ``SPIN_S``, then nap,
    calling ``check()`` after each nap (it returns True to stop waiting; then the old value comes back)."""
    value = spin(shared, index, old)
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


def await_command(shared: SharedStep, seq: int, conn: Connection) -> tuple[int, Any]:
    """The worker's wait for the caller's next sequence number after ``seq``: spin for ``SPIN_S``, then sleep
    on the pipe. Handshake: the worker sets ``ASLEEP`` and reads the number in one step under the shared
    lock; the caller sets the number and reads ``ASLEEP`` in one step, and rings if it was set. A bell
    that arrives after the worker already woke stays in the pipe and is read here the next time (or skipped
    by the command reader). Returns the new number and a command already read from the pipe, if any (never
    expected before the number moves, but not lost if it comes). EOFError: the caller is gone."""
    value = spin(shared, SEQ, seq)
    if value != seq:
        return value, None
    value = shared.sleep(True)
    try:
        while True:
            if value != seq:
                return value, None
            if conn.poll(SLEEP_CHECK_S):
                value = shared.get(SEQ)
                if value != seq:
                    return value, None
                message = conn.recv()  # a bell from an earlier wake (or EOFError)
                if message is not None:
                    return shared.get(SEQ), message
            value = shared.get(SEQ)
    finally:
        shared.sleep(False)
