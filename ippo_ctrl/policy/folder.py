"""The policy folder format, written and read here only.

A policy folder (``policies/<name>/``, a training run's ``policy/`` and ``snapshots/<steps>/``) holds:

* ``weights.npz``: ``w0, b0, ..., w{L-1}, b{L-1}`` (layer ``i`` maps ``x`` to ``w_i x + b_i``, each followed by
  ``tanh``, the last scaled by ``action_max``), ``obs_mean`` and ``obs_var`` (the observation statistics the
  input is normalised with) and ``log_std`` (the training policy's log standard deviation per action);
* ``config.json``: ``format`` (:data:`FORMAT_VERSION`), ``env_id`` and ``env_kwargs`` (the env it was trained
  in), ``observation_size``, ``action_size``, ``action_max``, ``action_low``/``action_high``, ``obs_clip``,
  ``obs_epsilon``, ``layers``, and its spec: ``observation`` and ``action``
  (:class:`~ippo_ctrl.policy.spec.PolicySpec`); optionally ``steps``, ``train_config`` and
  ``clearance_layer`` (:class:`~ippo_ctrl.policy.clearance.ClearanceLayer`).

:func:`write` adds the spec to a ``config.json`` that lacks it (derived from its ``env_kwargs``), so every
folder written carries it; :func:`read` accepts older folders without it (the policy derives it on load).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ippo_ctrl.exceptions import ConfigurationError, DataFileError
from ippo_ctrl.policy.spec import PolicySpec

FORMAT_VERSION = 1
WEIGHTS_FILE = "weights.npz"
CONFIG_FILE = "config.json"


def is_policy_folder(folder: str | Path) -> bool:
    """Whether ``folder`` holds a policy's ``config.json``."""
    return (Path(folder) / CONFIG_FILE).is_file()


def with_spec(meta: Mapping[str, Any]) -> dict[str, Any]:
    """``meta`` with ``format`` and its spec (``observation``, ``action``): the stored spec, else the one its
    ``env_kwargs`` and ``observation_size`` imply (placed before ``train_config``, after the sizes).

    Raises:
        ConfigurationError: The spec cannot be derived, or contradicts ``observation_size``.
    """
    spec = PolicySpec.from_meta(meta).to_dict()
    out: dict[str, Any] = {"format": FORMAT_VERSION}
    for key, value in meta.items():
        if key == "train_config":
            out.update(spec)
        out[key] = value
    out.update(spec)  # where train_config placed it, or at the end; keys already in meta keep their place
    out["format"] = FORMAT_VERSION
    return out


def write(folder: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Path:
    """Write ``weights.npz`` (``arrays``) and ``config.json`` (``meta`` with its spec, :func:`with_spec`) to
    ``folder``, made if missing; returns ``folder``."""
    folder = Path(folder)
    try:
        config = with_spec(meta)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigurationError(f"cannot write a policy to {folder}: its config is incomplete: {exc}") from exc
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(folder / WEIGHTS_FILE, **{name: np.asarray(array) for name, array in arrays.items()})
    (folder / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")
    return folder


def read_meta(folder: str | Path) -> dict[str, Any]:
    """``config.json`` of the policy in ``folder``, after checking its format (:class:`DataFileError`)."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / CONFIG_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise DataFileError(f"cannot load a policy from {folder}: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
        got = meta.get("format") if isinstance(meta, dict) else meta
        raise DataFileError(f"policy format must be {FORMAT_VERSION}. Got: {got!r} in {folder}")
    return meta


def read(folder: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays of ``weights.npz`` and the contents of ``config.json`` in ``folder`` (:class:`DataFileError`
    when either is missing or unreadable, or the format is not :data:`FORMAT_VERSION`)."""
    folder = Path(folder)
    meta = read_meta(folder)
    try:
        with np.load(folder / WEIGHTS_FILE) as data:
            weights = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise DataFileError(f"cannot load a policy from {folder}: {exc}") from exc
    return weights, meta
