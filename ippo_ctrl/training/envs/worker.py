"""The worker process of a :class:`ippo_ctrl.training.envs.vector.BatchedVectorEnv`: it steps its group of envs
through the shared block (:mod:`ippo_ctrl.training.envs.shared_step`) and answers commands on its pipe. Workers
run one thread each for OpenMP, BLAS and torch.
"""

from __future__ import annotations

import contextlib
import os
import sys
import traceback
from collections.abc import Iterator
from multiprocessing.connection import Connection
from typing import Any

from ippo_ctrl.exceptions import IppoCtrlError
from ippo_ctrl.training.envs.group import EnvGroup, Layout
from ippo_ctrl.training.envs.shared_step import CMD, ERROR, EXTRAS, SEQ, STEP, SharedStep, await_command

#: Environment variables that keep numerical libraries in a worker to one thread.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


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
def single_threaded_environ() -> Iterator[None]:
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


def serve_step(group: EnvGroup, shared: SharedStep, conn: Connection, sent: list[Layout | None]) -> int:
    """One step of the worker's group through the shared block; extras and errors go over the pipe. Returns
    the result flags."""
    try:
        result = group.step_into(shared.actions, shared.obs, shared.table)
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return ERROR
    if result.layout is not None and result.layout == sent[0] and not result.finals:
        return 0
    sent[0] = result.layout
    conn.send(("ok", result))
    return EXTRAS


def worker(
    conn: Connection, env_id: str, env_kwargs: dict[str, Any], count: int, raw: Any, spec: tuple, lock: Any
) -> None:
    limit_threads()
    group = None
    try:
        group = EnvGroup(env_id, env_kwargs, count)
        shared = SharedStep(raw, spec, lock)
        seq = shared.get(SEQ)  # before "ok": the caller's first command comes right after it
        conn.send(("ok", None))
        sent: list[Layout | None] = [None]  # the layout the caller last received
        while True:
            new, message = await_command(shared, seq, conn)
            if message is None and shared.get(CMD) == STEP:
                flags = serve_step(group, shared, conn, sent)
                seq = new
                shared.finish(seq, flags)
                continue
            while message is None:  # a command (after any bells), or EOFError: the caller is gone
                message = conn.recv()
            cmd, payload = message
            seq = shared.get(SEQ)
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
                shared.finish(seq, ERROR)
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
