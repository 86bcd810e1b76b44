"""Registers the training envs with Gymnasium once Gymnasium is imported, without importing it.

The deployable core never imports Gymnasium. Yet ``import ippo_ctrl`` followed by
``gymnasium.make("ippo_ctrl/UR5eReach-v0")`` should work as users expect. So ``import ippo_ctrl`` registers
the envs right away when Gymnasium is already loaded, and otherwise puts a finder on ``sys.meta_path`` that
registers them right after Gymnasium's own import finishes. On a robot PC without Gymnasium nothing happens.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
from collections.abc import Sequence
from types import ModuleType


def _register() -> None:
    import ippo_ctrl.training.envs  # noqa: F401  (registers on import)


class _RegisterAfterImport(importlib.abc.MetaPathFinder):
    """Finds nothing itself: on the import of ``gymnasium`` it wraps the real loader to register afterwards."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)  # once; also keeps the lookup below from finding this finder again
        spec = importlib.util.find_spec(fullname)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        loader = spec.loader
        exec_module = loader.exec_module

        def exec_then_register(module: ModuleType) -> None:
            exec_module(module)
            _register()

        loader.exec_module = exec_then_register  # type: ignore[method-assign]
        return spec


def install() -> None:
    """Register now if Gymnasium is loaded, else as soon as it is."""
    if "gymnasium" in sys.modules:
        _register()
    elif not any(isinstance(f, _RegisterAfterImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterAfterImport())
