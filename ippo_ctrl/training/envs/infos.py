"""Gymnasium's vector form of env infos (``key -> array over envs`` plus a ``_key`` presence mask), built from
per-env infos, joined over groups of envs, and spread over a subset of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: The scalar types an info value may have to travel in a step's table.
SCALARS = (bool, int, float, np.bool_, np.float64, np.float32, np.int64, np.int32)
SCALAR_TYPES = frozenset(SCALARS)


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
            scalar = isinstance(sample, SCALARS)
            array = np.zeros(n, dtype=np.asarray(sample).dtype) if scalar else np.full(n, None, dtype=object)
            for i, value in present:
                array[i] = value
            out[key] = array
        out[f"_{key}"] = mask
    return out


def concatenate_infos(parts: Sequence[dict[str, Any]], sizes: Sequence[int]) -> dict[str, Any]:
    """Join the vector infos of consecutive groups of envs (sizes ``sizes``) into one."""
    out: dict[str, Any] = {}
    keys = list(dict.fromkeys(key for part in parts for key in part if not key.startswith("_")))
    for key in keys:
        sample = next(part[key] for part in parts if key in part)
        if isinstance(sample, dict):
            out[key] = concatenate_infos([part.get(key, {}) for part in parts], sizes)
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


def scatter_infos(infos: Sequence[dict[str, Any]], indices: Sequence[int], n: int) -> dict[str, Any]:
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
