"""The deployable core runs on a robot PC with no simulator, no torch, no Gymnasium and no training code.

Two checks: a run of both shipped policies through 100 ``Controller.step`` cycles with those modules blocked
(what really gets imported), and a scan of every import statement in the core, including the ones inside
functions, which a run reaches only on some paths.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import ippo_ctrl

#: Top-level packages the core may never import.
FORBIDDEN_PACKAGES = ("torch", "pybullet", "pybullet_data", "mujoco", "gymnasium", "stable_baselines3", "ray")
#: ippo-ctrl's own packages that sit on top of the core.
UPPER_LAYERS = ("ippo_ctrl.training", "ippo_ctrl.sim", "ippo_ctrl.hardware", "ippo_ctrl.view", "ippo_ctrl.cli")
#: The core: these packages and modules of ``ippo_ctrl``.
CORE = ("robot", "scene", "policy", "safety", "control", "__init__.py", "exceptions.py", "_validate.py")
CORE_SUPPORT = ("_resources.py", "_gymnasium.py")
#: The imports of an upper layer that the core may make (file, module), each inside one function, with why.
ALLOWED_UPPER_IMPORTS = {
    # Policy.make_env rebuilds the env a policy was trained in through the training envs' make_env: imported
    # inside that method, so that a robot PC without the training extras never runs it.
    ("ippo_ctrl/policy/policy.py", "ippo_ctrl.training.envs.policy_env"),
    ("ippo_ctrl/policy/policy.py", "ippo_ctrl.training.envs.policy_env.make_env"),
}

BLOCK = f"""
import importlib.abc, sys
FORBIDDEN = {FORBIDDEN_PACKAGES!r}
UPPER = {UPPER_LAYERS!r}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in FORBIDDEN or name.startswith(UPPER):
            raise ImportError(f'blocked on purpose: {{name}}')
        return None
sys.meta_path.insert(0, Block())
"""

RUN_SHIPPED = """
import numpy as np
from ippo_ctrl import Controller, RobotState, Sphere
from ippo_ctrl.scene.sampling import START_Q
for name in ("ur5e_reach", "ur5e_reach_obstacles"):
    controller = Controller.from_pretrained(name)
    controller.set_target([0.45, 0.25, 0.35])
    if controller.policy.observation_size > 16:
        controller.set_obstacles([Sphere([0.3, -0.3, 0.5], 0.05), Sphere([0.6, 0.4, 0.2], 0.04)])
    q, qd = np.array(START_Q), np.zeros(6)
    queried = 0
    for k in range(100):
        cmd = controller.step(RobotState(q, qd, k * 0.002))
        assert cmd.status in ("ok", "limited"), (name, k, cmd.status, cmd.diagnostics.reason)
        queried += cmd.diagnostics.policy_queried
        q, qd = cmd.q, cmd.qd
    assert queried >= 4, queried
    assert np.linalg.norm(q - np.array(START_Q)) > 1e-3, "the arm did not move"
bad = sorted(m for m in sys.modules if m.split('.')[0] in FORBIDDEN or m.startswith(UPPER))
assert not bad, bad
print('ok')
"""


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_shipped_policies_step_with_the_upper_layers_blocked() -> None:
    result = _run(BLOCK + RUN_SHIPPED)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_the_block_really_blocks() -> None:
    for name in ("torch", "gymnasium", "pybullet", "ippo_ctrl.training.envs", "ippo_ctrl.hardware"):
        result = _run(BLOCK + f"import {name}\n")
        blocked = name.split(".")[0] if not name.startswith("ippo_ctrl") else ".".join(name.split(".")[:2])
        assert result.returncode != 0 and f"blocked on purpose: {blocked}" in result.stderr, name


def _core_files() -> list[Path]:
    root = Path(ippo_ctrl.__file__).parent
    files: list[Path] = []
    for entry in (*CORE, *CORE_SUPPORT):
        path = root / entry
        files.extend(sorted(path.rglob("*.py")) if path.is_dir() else [path])
    return files


def _imported_names(path: Path) -> list[str]:
    """Every module an import statement in ``path`` names (at module level or inside a function)."""
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
            names.extend(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def test_no_core_module_imports_an_upper_layer_or_a_training_package() -> None:
    files = _core_files()
    assert len(files) > 20, files  # the scan sees the core
    found = []
    for path in files:
        if path.name == "_gymnasium.py":  # registers the envs after Gymnasium's import, never imports it
            continue
        where = path.relative_to(path.parents[2]).as_posix()
        for name in _imported_names(path):
            if (where, name) in ALLOWED_UPPER_IMPORTS:
                continue
            if name.split(".")[0] in FORBIDDEN_PACKAGES or name.startswith(UPPER_LAYERS):
                found.append(f"{where}: {name}")
    assert not found, found


def test_the_scan_finds_a_forbidden_import(tmp_path: Path) -> None:
    sample = tmp_path / "sample.py"
    sample.write_text("def f():\n    from ippo_ctrl.training.envs import reach\n    import torch.nn\n")
    assert _imported_names(sample) == ["ippo_ctrl.training.envs", "ippo_ctrl.training.envs.reach", "torch.nn"]


def test_gymnasium_registers_the_envs_after_import_ippo_ctrl() -> None:
    code = (
        "import sys\nimport ippo_ctrl\nassert 'gymnasium' not in sys.modules\n"
        "import gymnasium\nassert 'ippo_ctrl/UR5eReach-v0' in gymnasium.registry\n"
        "assert 'ippo_ctrl/UR5eReachObstacles-v0' in gymnasium.registry\nprint('ok')\n"
    )
    result = _run(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
