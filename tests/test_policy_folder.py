"""The policy folder format: one writer and reader, the spec in every folder written, older folders derived."""

from __future__ import annotations

import ast
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import ippo_ctrl.training.rl.export as export_module
from ippo_ctrl._resources import data_dir
from ippo_ctrl.exceptions import DataFileError
from ippo_ctrl.policy import folder as policy_folder
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.policy.spec import PolicySpec

SHIPPED = ("ur5e_reach", "ur5e_reach_obstacles")


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_folder_stores_the_spec_its_env_kwargs_imply(name: str) -> None:
    meta = policy_folder.read_meta(data_dir("policies") / name)
    stored = PolicySpec.from_dict(meta)
    assert stored == PolicySpec.from_settings(meta["env_kwargs"], meta["observation_size"])
    assert stored.observation.robot == "ur5e_2f140" and stored.observation.tcp_frame == "tcp"
    assert list(meta)[-2:] != ["observation", "action"]  # placed beside the sizes, before train_config


@pytest.mark.parametrize("name", SHIPPED)
def test_a_folder_without_the_spec_derives_it_and_a_save_writes_it(tmp_path: Path, name: str) -> None:
    source = data_dir("policies") / name
    old = tmp_path / "old"
    old.mkdir()
    shutil.copy2(source / "weights.npz", old / "weights.npz")
    meta = json.loads((source / "config.json").read_text())
    legacy = {k: v for k, v in meta.items() if k not in ("observation", "action")}
    (old / "config.json").write_text(json.dumps(legacy, indent=2))
    policy = Policy.load(old)
    assert policy.spec == Policy.from_pretrained(name).spec
    saved = policy.save(tmp_path / "new")
    assert json.loads((saved / "config.json").read_text()) == meta  # the same config.json as the shipped one
    for key, array in Policy.load(saved).weights().items():
        np.testing.assert_array_equal(array, policy.weights()[key])


def test_a_spec_that_contradicts_its_env_kwargs_is_refused(tmp_path: Path) -> None:
    folder = Policy.random(37, (8, 8), env_kwargs={"obstacle_features": "gradient"}).save(tmp_path / "p")
    meta = json.loads((folder / "config.json").read_text())
    meta["env_kwargs"]["obstacle_features"] = "geometry"  # e.g. another policy's spec copied into this one
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(DataFileError, match=r"contradicts env_kwargs: obstacle_features 'gradient' \(env_kwargs give"):
        Policy.load(folder)
    meta["format"] = 2
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(DataFileError, match=r"policy format must be 1\. Got: 2"):
        Policy.load(folder)


def test_the_writer_adds_the_spec_before_the_training_record(tmp_path: Path) -> None:
    policy = Policy.random(16, (8, 8), env_kwargs={"robot": "ur5e_2f140"})
    meta = {k: v for k, v in policy.meta.items() if k not in ("observation", "action")} | {"train_config": {}}
    policy_folder.write(tmp_path, policy.weights(), meta)
    written = policy_folder.read_meta(tmp_path)
    assert list(written)[-3:] == ["observation", "action", "train_config"]
    assert written["observation"]["tcp_frame"] == "tcp" and written["action"]["mode"] == "delta"


def test_the_exporter_writes_through_the_one_writer_without_the_trainer(tmp_path: Path) -> None:
    from ippo_ctrl.training.rl.config import TrainConfig
    from ippo_ctrl.training.rl.networks import Actor
    from ippo_ctrl.training.rl.normalization import ObservationNormalizer

    imported = [
        node.module
        for node in ast.walk(ast.parse(Path(export_module.__file__).read_text()))
        if isinstance(node, ast.ImportFrom)
    ]
    assert "ippo_ctrl.training.rl.trainer" not in imported  # no import cycle with the trainer
    settings = {"robot": "ur5e_2f140", "obstacle_features": "gradient", "mode": "kinematic"}
    config = TrainConfig(env_id="ippo_ctrl/UR5eReachObstacles-v0", env_kwargs=settings, hidden=(8, 8))
    actor, norm = Actor(37, 6, 1.0, (8, 8), -1.0), ObservationNormalizer(37)
    norm.stats.mean = np.arange(37.0)
    folder = export_module.export_policy(tmp_path, config, actor, norm, -np.ones(6), np.ones(6), steps=123)
    policy = Policy.load(folder)
    assert policy.spec == PolicySpec.from_settings(settings, 37) and policy.meta["steps"] == 123
    np.testing.assert_array_equal(policy.weights()["obs_mean"], np.arange(37.0))
    assert policy.meta["train_config"] == json.loads(json.dumps(config.to_dict()))
