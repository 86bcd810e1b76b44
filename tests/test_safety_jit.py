"""The safety layer's compiled kernels share one disk cache stamp: changing any file of the package recompiles
every kernel, also those that call a kernel of the changed file (numba's own stamp covers one file)."""

from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path

from numba.core.registry import CPUDispatcher

import ippo_ctrl.safety
from ippo_ctrl.safety import _jit


def _kernels() -> list[tuple[str, CPUDispatcher]]:
    """Every numba dispatcher defined in a module of ``ippo_ctrl.safety``."""
    found = []
    for info in pkgutil.walk_packages(ippo_ctrl.safety.__path__, "ippo_ctrl.safety."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == module.__name__:
                found.append((f"{info.name}.{name}", obj))
    return found


def test_every_kernel_of_the_package_uses_the_package_stamp() -> None:
    kernels = _kernels()
    names = {name for name, _ in kernels}
    assert {"ippo_ctrl.safety.constraints.position.bounds", "ippo_ctrl.safety.filter.joint_bounds"} <= names
    for name, dispatcher in kernels:
        assert isinstance(dispatcher._cache, _jit._Cache), f"{name}: use ippo_ctrl.safety._jit.kernel, not njit"
        assert dispatcher._cache._impl.locator.get_source_stamp() == _jit.package_stamp(), name


def test_the_stamp_changes_with_any_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    first = _jit.source_stamp(tmp_path)
    assert _jit.source_stamp(tmp_path) == first
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")
    second = _jit.source_stamp(tmp_path)
    assert second != first
    (tmp_path / "c.py").write_text("")
    assert _jit.source_stamp(tmp_path) != second
