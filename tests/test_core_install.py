"""``pip install <repo>`` with no extras is the robot PC's install: it runs the Controller and the hardware loop
on a shipped policy, and brings no torch, no simulator and no Gymnasium.

The test builds a fresh venv in a temporary folder and installs the repository into it, non-editable (pip may
use its cache), so the wheel's own copies of ``policies/`` and ``robots/`` are what ``from_pretrained`` reads.
A minute or two; it runs in CI with the rest.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Installed only by the extras; none of them may be in the core venv.
NOT_IN_CORE = ("torch", "pybullet", "pybullet_data", "mujoco", "gymnasium", "stable_baselines3", "ray", "matplotlib")

pytestmark = pytest.mark.slow

RUN = """
import importlib.util, sys
from pathlib import Path
import numpy as np
import ippo_ctrl
from ippo_ctrl import Controller, RobotState, Sphere
from ippo_ctrl._resources import data_dir
from ippo_ctrl.hardware import ControlLoop, MockBackend, SimulatedClock
from ippo_ctrl.scene.sampling import START_Q

print(Path(ippo_ctrl.__file__).parent)
print(data_dir("policies"))
print(",".join(n for n in {not_in_core!r} if importlib.util.find_spec(n) is not None) or "-")
for name in ("ur5e_reach", "ur5e_reach_obstacles"):
    controller = Controller.from_pretrained(name)
    controller.set_target([0.45, -0.45, 0.35])
    if controller.policy.observation_size > 16:
        controller.set_obstacles([Sphere([0.30, -0.30, 0.30], 0.025)])
    q, qd = np.array(START_Q), np.zeros(6)
    statuses = set()
    for k in range(200):
        cmd = controller.step(RobotState(q, qd, k * 0.002))
        statuses.add(cmd.status)
        q, qd = cmd.q, cmd.qd
    moved = float(np.linalg.norm(q - np.array(START_Q)))
    print(name, ",".join(sorted(statuses)), f"{{moved:.4f}}")
controller = Controller.from_pretrained("ur5e_reach_obstacles")
controller.set_target([0.45, -0.45, 0.35])
with MockBackend(START_Q) as backend:  # the robot PC's loop against the mock robot, on simulated time
    result = ControlLoop(controller, backend, rate_hz=500, clock=SimulatedClock()).run(max_cycles=100)
print("loop", result.outcome, result.stats.cycles, result.reason)
print(",".join(sorted(m for m in sys.modules if m.split(".")[0] in {not_in_core!r})) or "-")
"""


@pytest.fixture(scope="module")
def core_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with ``pip install <repo>`` (the core dependencies only); returns its ``bin`` folder."""
    venv = tmp_path_factory.mktemp("core") / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", str(venv)], env=_clean_env(), check=True, capture_output=True, timeout=300
    )
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check", str(REPO)]
    done = subprocess.run(pip, env=_clean_env(), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"pip install of the core failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return venv / "bin"


def _clean_env() -> dict[str, str]:
    """This process's environment without what would let the core venv see the checkout or the full venv."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    return {**env, "OMP_NUM_THREADS": "1"}


def test_core_install_runs_the_controller_without_torch_or_a_simulator(core_venv: Path, tmp_path: Path) -> None:
    code = RUN.format(not_in_core=NOT_IN_CORE)
    done = subprocess.run(
        [str(core_venv / "python"), "-c", code], cwd=tmp_path, env=_clean_env(), capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-4000:]
    package, policies, installed, *runs, loop, modules = done.stdout.strip().splitlines()
    site = core_venv.parent / "lib"
    assert Path(package).is_relative_to(site), package  # the installed copy, not the checkout
    assert Path(policies) == Path(package) / "_data" / "policies"  # the wheel carries the shipped policies
    assert installed == "-", f"installed in the core venv: {installed}"
    assert modules == "-", f"imported in the core venv: {modules}"
    for line, name in zip(runs, ("ur5e_reach", "ur5e_reach_obstacles"), strict=True):
        got, statuses, moved = line.split()
        assert got == name and set(statuses.split(",")) <= {"ok", "limited"}, line
        assert float(moved) > 1e-3, f"{name}: the arm did not move"
    assert loop.startswith("loop completed 100 "), loop


def test_core_install_has_the_command_line_and_the_robot_libraries(core_venv: Path, tmp_path: Path) -> None:
    import ippo_ctrl

    done = subprocess.run(
        [str(core_venv / "ippo-ctrl"), "--version"], cwd=tmp_path, env=_clean_env(), capture_output=True, text=True
    )
    assert done.returncode == 0 and done.stdout.strip() == f"ippo-ctrl {ippo_ctrl.__version__}", done.stderr
    code = "import rtde_control, rtde_receive, can, daqp, ruckig, numba, pinocchio, coal, qpsolvers; print('ok')"
    done = subprocess.run([str(core_venv / "python"), "-c", code], cwd=tmp_path, env=_clean_env(), capture_output=True)
    assert done.returncode == 0 and done.stdout.strip() == b"ok", done.stderr
