"""Importing the project patches nothing of LeRobot or draccus (issue #38).

* a fresh interpreter that imports the plugin, every ``limt_lerobot`` module and every ``dataset_tools`` module
  still has LeRobot's ``dataset_writer.embed_images`` and draccus's ``decode_dataclass``;
* the batched image embedding is in place only inside ``batched_image_embedding()``, and LeRobot's function is
  back after the block, also when the block raises.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CHECK = r"""
import importlib, json, pkgutil, sys
import lerobot.datasets.dataset_writer as dw
from lerobot.datasets import io_utils
from draccus.parsers import decoding
originals = {"embed_images": dw.embed_images, "decode_dataclass": decoding.decode_dataclass}
assert originals["embed_images"] is io_utils.embed_images
imported, failed = [], {}
import lerobot_policy_limt, limt_lerobot, dataset_tools
for pkg in (lerobot_policy_limt, limt_lerobot, dataset_tools):
    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        try:
            importlib.import_module(info.name)
            imported.append(info.name)
        except ImportError as exc:  # an optional dependency (CALVIN's simulator) that is not installed
            failed[info.name] = repr(exc)
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
print(json.dumps({
    "imported": imported,
    "failed": failed,
    "embed_images": dw.embed_images is originals["embed_images"] is io_utils.embed_images,
    "decode_dataclass": decoding.decode_dataclass is originals["decode_dataclass"],
    "decode_dataclass_module": decoding.decode_dataclass.__module__,
}))
"""


@pytest.fixture(scope="module")
def after_imports():
    out = subprocess.run(
        [sys.executable, "-c", CHECK], cwd=ROOT, capture_output=True, text=True, timeout=600, check=False
    )
    assert out.returncode == 0, out.stderr[-4000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_project_leaves_lerobots_episode_writer_alone(after_imports):
    imported = after_imports["imported"]
    for name in (
        "lerobot_policy_limt.configuration_limt",
        "lerobot_policy_limt.modeling_limt",
        "limt_lerobot.data.writer",
        "limt_lerobot.data.lerobot_patch",
        "limt_lerobot.online.buffer",
        "limt_lerobot.cli",
        "dataset_tools.record_play",
        "dataset_tools.convert_calvin",
    ):
        assert name in imported, (name, after_imports["failed"].get(name))
    assert after_imports["embed_images"], "an import replaced lerobot.datasets.dataset_writer.embed_images"


def test_importing_the_project_leaves_draccus_decoding_alone(after_imports):
    assert after_imports["decode_dataclass"], "an import replaced draccus's decode_dataclass"
    assert after_imports["decode_dataclass_module"] == "draccus.parsers.decoding"


def test_the_batched_embedding_lives_only_inside_its_block():
    import lerobot.datasets.dataset_writer as dw
    from lerobot.datasets import io_utils

    from limt_lerobot.data.lerobot_patch import _embed_images_batched, batched_image_embedding

    assert dw.embed_images is io_utils.embed_images
    with batched_image_embedding() as swapped:
        assert swapped and dw.embed_images is _embed_images_batched
        with batched_image_embedding() as inner:  # nested: leaves the outer block's function in place
            assert not inner
        assert dw.embed_images is _embed_images_batched
    assert dw.embed_images is io_utils.embed_images
    with pytest.raises(RuntimeError), batched_image_embedding():
        raise RuntimeError("save_episode failed")
    assert dw.embed_images is io_utils.embed_images


def test_the_batched_embedding_writes_the_table_lerobots_writes(tmp_path):
    import datasets
    import numpy as np
    from lerobot.datasets import io_utils
    from PIL import Image

    from limt_lerobot.data.lerobot_patch import _embed_images_batched

    paths = []
    for i in range(3):
        p = tmp_path / f"{i}.png"
        Image.fromarray(np.full((4, 4, 3), 40 * i, np.uint8)).save(p)
        paths.append(str(p))
    features = datasets.Features({"img": datasets.Image(), "x": datasets.Value("int64")})
    ds = datasets.Dataset.from_dict({"img": paths, "x": [0, 1, 2]}, features=features)
    ours, theirs = _embed_images_batched(ds), io_utils.embed_images(ds)
    assert ours.with_format("arrow")[:].to_pylist() == theirs.with_format("arrow")[:].to_pylist()
    assert all(row["img"]["bytes"] for row in ours.with_format("arrow")[:].to_pylist())
