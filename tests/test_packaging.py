"""A wheel built from the repository carries robots/ and policies/ and finds them when installed."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("hatchling")
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(REPO)],
        check=True,
        capture_output=True,
        text=True,
    )
    (built,) = out.glob("ippo_ctrl-*.whl")
    return built


def test_wheel_contains_the_data_folders(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for path in (
        "ippo_ctrl/_data/robots/ur5e/ur5e.urdf",
        "ippo_ctrl/_data/robots/ur5e/ur5e_2f140.urdf",
        "ippo_ctrl/_data/robots/ur5e/limits.json",
        "ippo_ctrl/_data/policies/README.md",
        "ippo_ctrl/robot/model.py",
    ):
        assert path in names
    for policy in sorted(p.name for p in (REPO / "policies").iterdir() if (p / "config.json").is_file()):
        for file in ("config.json", "weights.npz"):  # what Policy.from_pretrained reads
            assert f"ippo_ctrl/_data/policies/{policy}/{file}" in names
    assert not any("__pycache__" in n or n.startswith(".venv") for n in names)
    assert any(n.endswith("entry_points.txt") for n in names)


def test_wheel_metadata_keeps_torch_and_the_simulators_in_the_extras(wheel: Path) -> None:
    """The core's requirements are the robot PC's; torch, pybullet, mujoco and Gymnasium come with extras."""
    import ippo_ctrl

    with zipfile.ZipFile(wheel) as zf:
        (meta,) = [n for n in zf.namelist() if n.endswith(".dist-info/METADATA")]
        lines = zf.read(meta).decode().splitlines()
    version = next(line.split(": ", 1)[1] for line in lines if line.startswith("Version: "))
    assert version == ippo_ctrl.__version__  # pyproject.toml and ippo_ctrl/__init__.py agree
    requires = [line.split(": ", 1)[1] for line in lines if line.startswith("Requires-Dist: ")]
    core = {r.split(";")[0].split(">")[0].split("=")[0].split("[")[0].strip() for r in requires if "extra ==" not in r}
    assert core == {"numpy", "pin", "coal", "daqp", "qpsolvers", "ruckig", "numba", "ur-rtde", "python-can"}
    extras = {line.split(": ", 1)[1] for line in lines if line.startswith("Provides-Extra: ")}
    assert {"sim", "train", "baselines", "sweep", "sim2sim", "view", "solvers", "dev", "all"} <= extras


def test_installed_wheel_finds_its_robot(wheel: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = (
        "import ippo_ctrl, numpy as np\n"
        "from ippo_ctrl._resources import data_dir\n"
        "from ippo_ctrl.robot import RobotModel\n"
        "print(ippo_ctrl.__file__)\n"
        "print(data_dir('robots'))\n"
        "print(RobotModel.from_name('ur5e').tcp_position(np.zeros(6)).round(4).tolist())\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, check=True, capture_output=True, text=True
    )
    package_file, robots_dir, tcp = result.stdout.strip().splitlines()
    assert package_file.startswith(str(site))  # the wheel's copy, not the checkout
    assert robots_dir == str(site / "ippo_ctrl" / "_data" / "robots")
    assert tcp == "[-0.8172, -0.2329, 0.0628]"
