"""The deployable parts import on a robot PC where no simulator is installed."""

from __future__ import annotations

import subprocess
import sys

BLOCK = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('pybullet', 'pybullet_data', 'mujoco') or name.startswith(
            ('ippo_ctrl.sim', 'ippo_ctrl.envs')
        ):
            raise ImportError(f'blocked on purpose: {name}')
        return None
sys.meta_path.insert(0, Block())
"""

DEPLOYABLE = (
    "ippo_ctrl",
    "ippo_ctrl.robot",
    "ippo_ctrl.features",
    "ippo_ctrl.scene",
    "ippo_ctrl.shapes",
    "ippo_ctrl.safety",
    "ippo_ctrl.smoothing",
    "ippo_ctrl.controller",
    "ippo_ctrl.hardware",  # PyBulletBackend imports the simulator only when it connects
)

#: What must run without the hardware layer: it imports the controller, never the other way round.
BELOW_HARDWARE = (
    "ippo_ctrl",
    "ippo_ctrl.robot",
    "ippo_ctrl.features",
    "ippo_ctrl.shapes",
    "ippo_ctrl.safety",
    "ippo_ctrl.smoothing",
    "ippo_ctrl.controller",
    "ippo_ctrl.rl.policy",
)


def test_deployable_modules_import_without_a_simulator() -> None:
    code = (
        BLOCK
        + "".join(f"import {m}\n" for m in DEPLOYABLE)
        + (
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'mujoco')"
            " or m.startswith(('ippo_ctrl.sim', 'ippo_ctrl.envs'))]\n"
            "assert not bad, bad\n"
            "print('ok')\n"
        )
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_controller_and_safety_never_import_the_hardware_layer() -> None:
    block = BLOCK.replace(
        "('ippo_ctrl.sim', 'ippo_ctrl.envs')\n", "('ippo_ctrl.sim', 'ippo_ctrl.envs', 'ippo_ctrl.hardware')\n"
    )
    assert block != BLOCK
    code = (
        block
        + "".join(f"import {m}\n" for m in BELOW_HARDWARE)
        + "bad = [m for m in sys.modules if m.startswith('ippo_ctrl.hardware')]\nassert not bad, bad\nprint('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_the_block_really_blocks() -> None:
    result = subprocess.run([sys.executable, "-c", BLOCK + "import pybullet\n"], capture_output=True, text=True)
    assert result.returncode != 0 and "blocked on purpose: pybullet" in result.stderr


def test_the_hardware_layer_imports_ur_rtde_only_on_connect() -> None:
    code = (
        "import sys\nimport ippo_ctrl.hardware\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('rtde_receive', 'rtde_control', 'rtde_io')]\n"
        "assert not bad, bad\nprint('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
