"""The one-place rules of ``limt_lerobot.data``, ``limt_lerobot.io`` and ``scene.gripper_command``: the
feature keys are LeRobot's where LeRobot names them, the dataset tools stay torch-free (why the keys are
written out), one gripper rule for every kind of value, and atomic writes leave no temporary file."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import torch

from limt_lerobot.data import keys, schema
from limt_lerobot.io import atomic_write_json, atomic_write_text
from limt_lerobot.tasks import scene as S


def test_keys_are_lerobots_names():
    import lerobot.utils.constants as constants

    for name, value in keys.LEROBOT_NAMES.items():
        assert getattr(constants, name) == value, name
    assert keys.IMAGE_KEY.startswith(constants.OBS_IMAGES + ".")
    assert schema.LEROBOT_DEFAULT_FEATURES == constants.DEFAULT_FEATURES


def test_dataset_tools_do_not_import_torch():
    code = (
        "import sys, dataset_tools.cli, dataset_tools.convert_calvin, dataset_tools.relabel, "
        "limt_lerobot.data; print(sorted(m for m in ('torch', 'lerobot') if m in sys.modules))"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    ).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_gripper_rule_is_one_for_floats_arrays_and_tensors():
    values = [float("nan"), -float("inf"), -1e-30, -0.0, 0.0, 1e-30, 0.3, float("inf")]
    want = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    assert [S.gripper_command(v) for v in values] == want
    assert S.gripper_command(np.asarray(values, np.float32)).tolist() == want
    assert S.gripper_command(torch.tensor(values)).tolist() == want


def test_atomic_writes(tmp_path):
    path = tmp_path / "sub" / "x.json"
    atomic_write_json(path, {"a": np.float32(0.5), "b": np.arange(2), "p": tmp_path})
    assert json.loads(path.read_text()) == {"a": 0.5, "b": [0, 1], "p": str(tmp_path)}
    atomic_write_text(path, "over")
    assert path.read_text() == "over" and sorted(p.name for p in path.parent.iterdir()) == ["x.json"]
