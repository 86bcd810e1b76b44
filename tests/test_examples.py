"""The examples in examples/ run and do what their docstrings say."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"


def test_controller_loop_example_reaches_sub_millimetre() -> None:
    spec = importlib.util.spec_from_file_location("controller_loop", EXAMPLES / "01_controller_loop.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main() < 1e-3  # hybrid mode: the model-based term finishes the reach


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
