"""A group of envs stepped one after another in one process, with same-step autoreset: this process's share
of a :class:`ippo_ctrl.training.envs.vector.BatchedVectorEnv`, or a worker's.

**Batched groups.** Where a group's envs are of one class with a ``step_batch(envs, actions)`` method (the
reaching envs: :meth:`ippo_ctrl.training.envs.reach.UR5eReachEnv.step_batch`) and wear only the wrappers
``gymnasium.make`` adds (:data:`PASS_THROUGH`), the group steps them in one call from its second step on: a
step's arithmetic is done once for the group on arrays, and only the joint motion and the distance queries run
per env. Other envs, or envs behind other wrappers (``TimeLimit`` from ``max_episode_steps``), are stepped one
by one.
"""

from __future__ import annotations

import functools
import itertools
import operator
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from ippo_ctrl.training.envs.infos import SCALAR_TYPES, stack_infos
from ippo_ctrl.training.envs.shared_step import MAX_INFO_COLUMNS

#: A group's info layout: (key, dtype) of each scalar info value, in table column order.
Layout = tuple[tuple[str, str], ...]


class GroupResult(NamedTuple):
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


class EnvGroup:
    """Envs stepped one after another in one process, with same-step autoreset."""

    def __init__(self, env_id: str, env_kwargs: dict[str, Any], count: int) -> None:
        import ippo_ctrl  # noqa: F401  (registers the ids in a fresh process)

        self.envs = [gym.make(env_id, **env_kwargs) for _ in range(count)]
        self._layout: Layout | None = None
        self._getter: Callable[[dict[str, Any]], tuple[Any, ...]] | None = None  # an info's values, layout order
        self._batch: Any = _UNDECIDED  # the envs' batched step (see batch_stepper), None, or not yet known

    def reset(self, seeds: Sequence[int | None], options: dict[str, Any] | None) -> tuple[np.ndarray, dict]:
        results = [env.reset(seed=s, options=options) for env, s in zip(self.envs, seeds, strict=True)]
        return np.stack([r[0] for r in results]), stack_infos([r[1] for r in results])

    def step_into(self, actions: np.ndarray, obs_out: np.ndarray, table_out: np.ndarray) -> GroupResult:
        """Step env ``i`` with ``actions[i]``; its observation goes to ``obs_out[i]``, its reward, flags and
        scalar infos to ``table_out[i]``.

        The hot path: while every info holds the keys of the group's layout (read in the layout's order, so
        the order an env wrote them in does not matter) and only scalars, each row is built as the env
        answers and the types are checked once for the whole table."""
        if self._batch is not None and self._batch is not _UNDECIDED:
            return self._step_batched(actions, obs_out, table_out)
        if self._batch is _UNDECIDED:  # after this first step the wrappers' checks have run
            self._batch = batch_stepper(self.envs)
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
        if packed and SCALAR_TYPES.issuperset(map(type, itertools.chain.from_iterable(rows))):
            table_out[:, : 3 + m] = rows
            return GroupResult(self._layout, None, finals)
        layout = self._scalar_layout(infos)  # the first step, or the infos changed
        if layout is None:
            table_out[:, :3] = [row[:3] for row in rows]
            return GroupResult(None, stack_infos(infos), finals)
        getter = self._getter
        table_out[:, : 3 + len(layout)] = [(*row[:3], *getter(info)) for row, info in zip(rows, infos, strict=True)]
        return GroupResult(layout, None, finals)

    def _step_batched(self, actions: np.ndarray, obs_out: np.ndarray, table_out: np.ndarray) -> GroupResult:
        """:meth:`step_into` through the envs' own batched step: their arrays go to the table as they are."""
        out = self._batch(actions)
        infos = out.infos
        layout = array_layout(infos, len(self.envs))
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
            return GroupResult(layout, None, finals)
        each = [{key: values[i].item() for key, values in infos.items()} for i in range(len(self.envs))]
        for i, info in resets.items():
            each[i] = info
        return GroupResult(None, stack_infos(each), finals)

    def _scalar_layout(self, infos: Sequence[dict[str, Any]]) -> Layout | None:
        """The table layout of these infos (and the getter of its values), or None unless every one holds
        the same keys, all scalars (at most ``MAX_INFO_COLUMNS``)."""
        first = infos[0]
        keys = tuple(first)
        self._layout, self._getter = None, None
        if len(keys) > MAX_INFO_COLUMNS:
            return None
        for info in infos:
            if info.keys() != first.keys() or not SCALAR_TYPES.issuperset(map(type, info.values())):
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
PASS_THROUGH = (gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker)
_UNDECIDED = object()


def batch_stepper(envs: Sequence[gym.Env]) -> Callable[[np.ndarray], Any] | None:
    """The envs' batched step, ``actions -> result``, where the envs are of one class with a
    ``step_batch(envs, actions)`` method (as :meth:`ippo_ctrl.training.envs.reach.UR5eReachEnv.step_batch`) and wear
    only :data:`PASS_THROUGH` wrappers; else None (the group steps them one by one).

    ``step_batch`` returns an object with ``obs`` (n, ...), ``reward``, ``terminated``, ``truncated`` (n,)
    and ``infos`` (a dict of arrays of shape (n,)), the same values as the envs' own steps."""
    raw = []
    for env in envs:
        while isinstance(env, gym.Wrapper):
            if type(env) not in PASS_THROUGH:
                return None
            env = env.env
        raw.append(env)
    cls = type(raw[0])
    step_batch = getattr(cls, "step_batch", None)
    if not callable(step_batch) or any(type(env) is not cls for env in raw):
        return None
    return functools.partial(step_batch, raw)


def array_layout(infos: dict[str, Any], n: int) -> Layout | None:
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


def group_infos(part: GroupResult, table: np.ndarray) -> dict[str, Any]:
    """A group's vector infos, from its rows of the table or as sent."""
    if part.layout is None:
        return part.infos or {}
    n = table.shape[0]
    infos: dict[str, Any] = {}
    for j, (key, dtype) in enumerate(part.layout, start=3):
        infos[key] = table[:, j].astype(dtype)
        infos[f"_{key}"] = np.ones(n, dtype=bool)
    return infos
