"""The deployable policy: a trained actor in numpy, deterministic, for one observation at a time.

It imports neither torch nor a simulator, so the Controller can load it on a robot PC. A policy folder
(``policies/<name>/`` or a training run's ``policy/``; format: :mod:`ippo_ctrl.policy.folder`) holds
``weights.npz`` (layers, observation statistics, log-std) and ``config.json`` (sizes, action bounds, the
env and training config, and the policy's observation and action spec, :class:`~ippo_ctrl.policy.spec.PolicySpec`).

A policy knows what it reads: :meth:`Policy.act` names the policy's observation when it is given another
shape, and refuses a first observation whose TCP position is another shipped robot's
(:meth:`Policy.check_observation`); :meth:`Policy.make_env` rebuilds the env it was trained in.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ippo_ctrl import _validate
from ippo_ctrl._resources import data_dir
from ippo_ctrl.exceptions import ConfigurationError, DataFileError, InvalidInputError, UnknownNameError
from ippo_ctrl.policy import folder as policy_folder
from ippo_ctrl.policy.folder import FORMAT_VERSION
from ippo_ctrl.policy.spec import REMEDY, TCP_TOLERANCE_M, PolicyMismatchError, PolicySpec, check_match
from ippo_ctrl.robot.model import ROBOTS, RobotModel

if TYPE_CHECKING:
    from ippo_ctrl.policy.clearance import ClearanceLayer

__all__ = ["FORMAT_VERSION", "Policy"]


class Policy:
    """A trained actor: ``act(obs)`` returns the mean action ``a_max tanh(f(normalise(obs)))``, passed through
    its :class:`~ippo_ctrl.policy.clearance.ClearanceLayer` when it was trained with one (``clearance_layer``
    in ``config.json``).

    Args:
        weights: ``w0, b0, ..., obs_mean, obs_var, log_std`` as in ``weights.npz``.
        meta: The contents of ``config.json``; without ``observation`` and ``action`` (an older folder's) the
            spec is derived from ``env_kwargs`` and ``observation_size``.

    Raises:
        DataFileError: Missing or malformed weights or sizes.
        ConfigurationError: A spec that contradicts the sizes, or that ``env_kwargs`` cannot give.
    """

    def __init__(self, weights: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        try:
            layers = int(meta["layers"])
            self._w = [np.ascontiguousarray(weights[f"w{i}"], dtype=np.float64) for i in range(layers)]
            self._b = [np.asarray(weights[f"b{i}"], dtype=np.float64) for i in range(layers)]
            self._mean = np.asarray(weights["obs_mean"], dtype=np.float64)
            self._var = np.asarray(weights["obs_var"], dtype=np.float64)
            self._log_std = np.asarray(weights.get("log_std", np.zeros(int(meta["action_size"]))), dtype=np.float64)
            self._inv_std = 1.0 / np.sqrt(self._var + meta["obs_epsilon"])
            self.observation_size = int(meta["observation_size"])
            self.action_size = int(meta["action_size"])
            self.action_max = float(meta["action_max"])
            clip = meta.get("obs_clip")
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFileError(f"policy files are incomplete or malformed: {exc!r}") from exc
        self._clip = 1e12 if clip is None else float(clip)  # "no clip": bounds far beyond any observation
        #: What the policy reads and what its action means (stored in ``config.json``, or derived).
        self.spec: PolicySpec = PolicySpec.from_meta(meta)
        self.clearance_layer = _clearance_layer(meta.get("clearance_layer"))
        if self.clearance_layer is not None and self.clearance_layer.n_obstacles != self.spec.observation.n_obstacles:
            raise DataFileError(
                f"the policy's clearance_layer must have the observation's {self.spec.observation.n_obstacles} "
                f"obstacles. Got: {self.clearance_layer.n_obstacles}"
            )
        #: ``config.json``'s contents, with the spec.
        self.meta: dict[str, Any] = policy_folder.with_spec(meta)
        self.env_id: str = meta.get("env_id", "")
        self.env_kwargs: dict[str, Any] = dict(meta.get("env_kwargs", {}))
        self._observation_checked = False  # whether an observation's TCP was checked (check_observation)
        if self._w[0].shape[1] != self.observation_size or self._w[-1].shape[0] != self.action_size:
            raise DataFileError(
                f"policy weights do not match its sizes: first layer {self._w[0].shape}, last {self._w[-1].shape}, "
                f"observation_size {self.observation_size}, action_size {self.action_size}"
            )
        # Inference form: the normalisation (x - mean) / std folds into the first layer, the clip at +-clip
        # standard deviations becomes a clip of x itself, and the layers run in float32 (half the memory
        # traffic of a 256 x 256 matrix-vector product, which dominates).
        std = 1.0 / self._inv_std
        self._lo = self._mean - self._clip * std
        self._hi = self._mean + self._clip * std
        w0 = self._w[0] * self._inv_std[None, :]
        b0 = self._b[0] - w0 @ self._mean
        self._fw = [w0.astype(np.float32), *(w.astype(np.float32) for w in self._w[1:])]
        self._fb = [b0.astype(np.float32), *(b.astype(np.float32) for b in self._b[1:])]

    @classmethod
    def random(
        cls,
        observation_size: int = 19,
        hidden: tuple[int, ...] = (256, 256),
        seed: int = 0,
        scale: float = 1.0,
        env_kwargs: dict[str, Any] | None = None,
    ) -> Policy:
        """An untrained policy with seeded random weights (for testing a safety layer that must hold for any
        policy): each layer ``N(0, scale^2 / fan_in)``, biases ``N(0, (0.1 scale)^2)``, no normalisation."""
        rng = np.random.default_rng(seed)
        sizes = [observation_size, *hidden, 6]
        weights: dict[str, np.ndarray] = {}
        for i in range(len(sizes) - 1):
            weights[f"w{i}"] = scale * rng.normal(size=(sizes[i + 1], sizes[i])) / np.sqrt(sizes[i])
            weights[f"b{i}"] = 0.1 * scale * rng.normal(size=sizes[i + 1])
        weights.update(obs_mean=np.zeros(observation_size), obs_var=np.ones(observation_size), log_std=np.zeros(6))
        meta = {
            "format": FORMAT_VERSION,
            "env_id": "ippo_ctrl/UR5eReachObstacles-v0" if observation_size > 16 else "ippo_ctrl/UR5eReach-v0",
            "env_kwargs": dict(env_kwargs or {}),
            "observation_size": observation_size,
            "action_size": 6,
            "action_max": 1.0,
            "obs_clip": 10.0,
            "obs_epsilon": 1e-8,
            "layers": len(sizes) - 1,
        }
        return cls(weights, meta)

    def weights(self) -> dict[str, np.ndarray]:
        """The arrays of ``weights.npz`` (float64 copies): ``w0, b0, ..., obs_mean, obs_var, log_std``."""
        arrays = {f"w{i}": w for i, w in enumerate(self._w)} | {f"b{i}": b for i, b in enumerate(self._b)}
        arrays.update(obs_mean=self._mean, obs_var=self._var, log_std=self._log_std)
        return {name: array.copy() for name, array in arrays.items()}

    def save(self, folder: str | Path) -> Path:
        """Write ``weights.npz`` and ``config.json`` to ``folder`` (:func:`ippo_ctrl.policy.folder.write`; what
        :meth:`load` reads)."""
        return policy_folder.write(folder, self.weights(), self.meta)

    @classmethod
    def load(cls, folder: str | Path) -> Policy:
        """The policy in ``folder`` (:func:`ippo_ctrl.policy.folder.read`); :class:`DataFileError` when its
        files are missing, malformed or contradict each other."""
        weights, meta = policy_folder.read(folder)
        try:
            return cls(weights, meta)
        except ConfigurationError as exc:
            raise DataFileError(f"the policy in {folder} is inconsistent: {exc}") from exc

    @classmethod
    def from_pretrained(cls, name: str) -> Policy:
        """A policy shipped in ``policies/<name>/`` (``ur5e_reach``, ``ur5e_reach_obstacles``)."""
        root = data_dir("policies")
        shipped = sorted(p.name for p in root.iterdir() if policy_folder.is_policy_folder(p))
        if name not in shipped:
            raise UnknownNameError(f"unknown policy {name!r}. Expected one of: {', '.join(shipped) or '(none)'}")
        return cls.load(root / name)

    @property
    def action_mode(self) -> str:
        """``"delta"`` (joint increments [rad]) or ``"absolute"`` (joint targets [rad]): ``spec.action.mode``."""
        return self.spec.action.mode

    def make_env(self, allow_mismatch: bool = False, **overrides: Any) -> Any:
        """The Gymnasium env this policy was trained in: its ``env_id`` and ``env_kwargs`` with the training-only
        settings off, as the evaluation protocol runs it, then ``overrides`` (e.g. ``mode="kinematic"``,
        ``render_mode="human"``). Needs the training extras (Gymnasium, PyBullet for the physics mode).

        Raises:
            PolicyMismatchError: ``overrides`` change what the policy reads (robot, obstacle slots, actions);
                ``allow_mismatch=True`` warns instead.
        """
        # The one place where the core reaches the training package (tests/test_import_rules.py allows this
        # import alone): lazily, so that a robot PC without the training extras never imports it.
        from ippo_ctrl.training.envs.policy_env import make_env

        return make_env(self, allow_mismatch=allow_mismatch, **overrides)

    def check_observation(self, obs: object, allow_mismatch: bool = False) -> None:
        """Check that ``obs`` describes this policy's robot and TCP: its TCP position must be the forward
        kinematics of its joint positions on ``spec.observation.robot`` (within ``TCP_TOLERANCE_M``).

        :meth:`act` runs the same check on its first observation and raises only when that observation's TCP
        is another shipped robot's (a synthetic observation passes); this check is strict. The Controller runs
        it once at construction. The robot models it needs load here (milliseconds), never in a later call.

        Raises:
            PolicyMismatchError: The TCP differs (``allow_mismatch=True`` warns instead), or the shape does.
        """
        self._observation_checked = True
        problem = self._tcp_problem(self._input(obs), strict=True)
        check_match([problem] if problem else [], "the observation", REMEDY, allow_mismatch)

    def act(self, obs: object) -> np.ndarray:
        """The deterministic action for one observation of shape (observation_size,); shape (action_size,).
        A policy with a clearance layer returns the network's action after the layer (see the class doc).

        Raises:
            PolicyMismatchError: ``obs`` has another shape than this policy's observation, or the first
                observation's TCP position is another shipped robot's (:meth:`check_observation`).
            InvalidInputError: ``obs`` is not finite.
        """
        x = self._input(obs)
        action = self._network(x)
        return action if self.clearance_layer is None else self.clearance_layer.apply(x, action)

    def act_network(self, obs: object) -> np.ndarray:
        """:meth:`act` without the clearance layer (the network's own action; :meth:`act` itself for a policy
        without one)."""
        return self._network(self._input(obs))

    def _input(self, obs: object) -> np.ndarray:
        """``obs`` as a checked float64 array of shape (observation_size,); the first one's TCP checked."""
        try:
            x = _validate.vector(obs, self.observation_size, "observation")
        except InvalidInputError as exc:
            raise self._shape_error(obs, exc) from None
        if not self._observation_checked:
            self._observation_checked = True
            problem = self._tcp_problem(x, strict=False)
            if problem:
                raise PolicyMismatchError(
                    f"the observation differs from what the policy was trained with: {problem}. {REMEDY}"
                )
        return x

    def _shape_error(self, obs: object, error: InvalidInputError) -> InvalidInputError:
        """``error`` itself, or, when ``obs`` has another shape than this policy's observation, the mismatch
        with what the policy reads and how to get it."""
        try:
            shape = np.shape(obs)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return error
        if shape == (self.observation_size,):
            return error
        return PolicyMismatchError(
            f"{error}: this policy reads {self.spec.observation.describe()}. Run it in the env it was trained "
            "in (policy.make_env()) or in a Controller (Controller(policy), Controller.from_pretrained(name))"
        )

    def _tcp_problem(self, x: np.ndarray, strict: bool) -> str:
        """How ``x``'s TCP position differs from this policy's robot's, or '' (also when the policy's robot or
        TCP is not a shipped one, which leaves nothing to compare with). Not ``strict``: '' unless ``x``'s TCP
        is another shipped robot's."""
        spec = self.spec.observation
        if spec.robot not in ROBOTS or ROBOTS[spec.robot][2] != spec.tcp_frame:
            return ""
        error = spec.tcp_error_m(x, RobotModel.from_name(spec.robot))
        if error <= TCP_TOLERANCE_M:
            return ""
        others = [
            name
            for name in ROBOTS
            if name != spec.robot and spec.tcp_error_m(x, RobotModel.from_name(name)) <= TCP_TOLERANCE_M
        ]
        if not (others or strict):
            return ""
        source = f"robot {others[0]!r} (TCP {ROBOTS[others[0]][2]!r})" if others else "another robot or TCP"
        return (
            f"its TCP position is {1000 * error:.1f} mm from the policy's (TCP {spec.tcp_frame!r} of robot "
            f"{spec.robot!r} at the observation's joint positions): it comes from {source}"
        )

    def _network(self, x: np.ndarray) -> np.ndarray:
        """The network's mean action for a checked observation ``x`` (float32 inside, float64 out)."""
        h = np.minimum(np.maximum(x, self._lo), self._hi).astype(np.float32)
        last = len(self._fw) - 1
        for i, (w, b) in enumerate(zip(self._fw, self._fb, strict=True)):
            h = w @ h
            h += b
            np.tanh(h, out=h)
            if i == last:
                h *= self.action_max
        return h.astype(np.float64)

    def act_reference(self, obs: object) -> np.ndarray:
        """:meth:`act` computed the plain way (float64, explicit normalisation); for tests."""
        x = self._input(obs)
        h = np.clip((x - self._mean) * self._inv_std, -self._clip, self._clip)
        last = len(self._w) - 1
        for i, (w, b) in enumerate(zip(self._w, self._b, strict=True)):
            h = w @ h + b
            h = np.tanh(h) if i < last else self.action_max * np.tanh(h)
        return h if self.clearance_layer is None else self.clearance_layer.apply(x, h)


def _clearance_layer(fields: dict[str, Any] | None) -> ClearanceLayer | None:
    """The policy's clearance layer from its ``config.json`` entry, or None when it has none."""
    if fields is None:
        return None
    from ippo_ctrl.policy.clearance import ClearanceLayer  # only such a policy needs the QP solver

    try:
        return ClearanceLayer.from_dict(fields)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataFileError(f"the policy's clearance_layer is malformed: {exc!r}") from exc
