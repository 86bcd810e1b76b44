"""The examples in examples/ run and do what their docstrings say."""

from __future__ import annotations

import importlib.util
import re
import shutil
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"


def test_controller_loop_example_reaches_sub_millimetre() -> None:
    spec = importlib.util.spec_from_file_location("controller_loop", EXAMPLES / "01_controller_loop.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main() < 1e-3  # hybrid mode: the model-based term finishes the reach


def _example(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name.removesuffix(".py"), EXAMPLES / name)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shield_example_keeps_every_clearance_and_brakes_on_dropouts() -> None:
    results = _example("02_shield.py").main(seconds=1.5)
    assert {"ur5e random", "ur5e teleop"} <= set(results)
    for name, r in results.items():
        assert r["min_clearance_m"] >= 0.01 - 1e-6, name  # the table's clearance, the smallest
        assert r["limited"], name  # both streams ask for more than the arm may do
    assert results["ur5e teleop"]["limited"]["command not finite"] > 0
    assert results["ur5e random"]["limited"]["velocity"] > 0


def test_a_stable_baselines3_policy_runs_through_the_shield() -> None:
    pytest.importorskip("stable_baselines3")
    result = _example("03_sb3_shield.py").main(steps=512)
    assert result["min_clearance_m"] >= 0.01 - 1e-6
    assert np.isfinite(result["error_m"])


def test_readme_python_blocks_run_in_order() -> None:
    """Every ```python block of the README runs, top to bottom in one namespace, as a reader would paste them."""
    blocks = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S)
    assert len(blocks) >= 4
    namespace: dict[str, object] = {}
    for k, block in enumerate(blocks):
        exec(compile(block, f"README.md python block {k}", "exec"), namespace)
        if k == 0:  # the controller loop, hybrid mode: the model-based term finishes the reach
            controller, q = namespace["controller"], namespace["q"]
            assert np.linalg.norm(controller.robot.tcp_position(q) - controller.target) < 1e-3
    for name in ("result", "moving"):  # the closed loop in PyBullet
        assert not namespace[name].contact, name


@pytest.mark.parametrize("page", ["docs/training.md", "docs/cells.md"])
def test_a_docs_pages_python_blocks_run_in_order(page: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The python blocks of a docs page run top to bottom in one namespace, in a folder that holds a copy of
    the repository's ``cells/`` (what a block may read or write stays out of the checkout)."""
    pytest.importorskip("gymnasium")
    shutil.copytree(REPO / "cells", tmp_path / "cells")
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", (REPO / page).read_text(), re.S)
    assert blocks, f"{page} has no python block"
    namespace: dict[str, object] = {}
    for k, block in enumerate(blocks):
        exec(compile(block, f"{page} python block {k}", "exec"), namespace)
