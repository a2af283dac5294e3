"""8-frame windows per second through LeRobot's loader, beside a training step of the policy.

    python bench/load_speed.py                               # generate + convert a small dataset, measure
    python bench/load_speed.py --dataset data/calvin_d --batch-size 32 --batches 30
    python bench/load_speed.py --train-step-seconds 0.9      # compare with a known step time

Windows are what offline training reads: ``delta_timestamps`` of 8 frames (H = 8) for the image, the
state, the scene state, the action and the reward, through ``LeRobotDataset`` and a shuffled
``torch.utils.data.DataLoader`` with 0 and 2 worker processes. ``loader_s_per_batch`` is the time one
batch takes to load; with 2 workers it overlaps training, so the loader keeps up while it is below the
training step's time.

The training step: ``--train-step-seconds`` gives it; otherwise, if ``lerobot_policy_limt`` imports,
``measure_train_step`` times one step of the policy's cpu config on a batch of this loader. That
measurement is the policy owner's to finish (see the function); until then the JSON says why it is
missing instead of holding a made-up number.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

H = 8
KEYS = ("observation.images.static", "observation.state", "observation.scene_state", "action", "next.reward")


def build_dataset(work: Path, frames: int) -> Path:
    from dataset_tools.convert_calvin import convert_calvin
    from dataset_tools.synthetic import make_synthetic_split

    recordings = max(1, frames // 400)
    make_synthetic_split(work / "split", n_recordings=recordings, frames_per_recording=400, seed=0,
                         compressed=False, extra_keys=False)
    out = work / "dataset"
    convert_calvin(work / "split", out, progress=False)
    return out


def open_dataset(root: Path, fps: int = 30):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delta = {k: [i / fps for i in range(H)] for k in KEYS}
    return LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=delta, video_backend="pyav")


def measure_loader(ds, batch_size: int, batches: int, workers: int, warmup: int = 2) -> dict:
    import torch

    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=workers,
                                         drop_last=True, persistent_workers=workers > 0,
                                         generator=torch.Generator().manual_seed(0))
    it = iter(loader)
    for _ in range(warmup):
        next(it)
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        n += b["action"].shape[0]
    dt = time.perf_counter() - t0
    shape = tuple(b["observation.images.static"].shape)
    del it, loader
    return {"num_workers": workers, "batch_size": batch_size, "batches": batches, "seconds": round(dt, 3),
            "windows_per_s": round(n / dt, 1), "loader_s_per_batch": round(dt / batches, 4),
            "image_batch_shape": list(shape)}


def grouped_query_patch():
    """A candidate fix for LeRobot 0.6.1's reader, measured beside the stock one (not used by the tools).

    ``DatasetReader._query_hf_dataset`` fetches each windowed key separately; because the dataset has a
    custom transform, every fetch formats whole rows, so each window decodes its 8 images once per
    windowed key (5 keys: 40 PNG decodes instead of 8). Fetching the rows once per distinct index list
    decodes each image once. Returns an undo function.
    """
    import torch
    from lerobot.datasets import dataset_reader as dr

    original = dr.DatasetReader._query_hf_dataset

    def _query_hf_dataset(self, query_indices):
        groups: dict[tuple, list[str]] = {}
        for key, q_idx in query_indices.items():
            if key in self._meta.video_keys:
                continue
            rel = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
            groups.setdefault(tuple(rel), []).append(key)
        result = {}
        for rel, keys in groups.items():
            rows = self.hf_dataset[list(rel)]
            for key in keys:
                result[key] = torch.stack(rows[key])
        return result

    dr.DatasetReader._query_hf_dataset = _query_hf_dataset
    return lambda: setattr(dr.DatasetReader, "_query_hf_dataset", original)


def measure_train_step(ds, batch_size: int) -> tuple[float | None, str]:
    """Seconds per training step of the LIMT policy's cpu config on a batch of ``ds``, or (None, reason).

    The explicit path for the policy's owner: build the policy from ``configs/cpu.json`` the way
    lerobot-train does (config, pre-processor with the dataset stats, policy), then time
    ``loss, _ = policy.forward(batch); loss.backward(); optimizer.step()`` over a few batches after a
    warm-up. Until that is written this returns None with the reason.
    """
    try:
        import lerobot_policy_limt  # noqa: F401
    except ImportError as exc:
        return None, f"lerobot_policy_limt not importable ({exc})"
    cfg = ROOT / "configs" / "cpu.json"
    if not cfg.is_file():
        return None, f"{cfg} not found"
    return None, ("lerobot_policy_limt imports, but measure_train_step is not wired to the policy yet "
                  "(bench/load_speed.py: build the cpu config's policy and time forward/backward/step)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default=None, help="a converted dataset (default: generate ~2,400 frames)")
    ap.add_argument("--frames", type=int, default=2400, help="frames of the generated dataset")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--train-step-seconds", type=float, default=None,
                    help="seconds per training step to compare with (default: measure it if the policy imports)")
    ap.add_argument("--grouped-query", action=argparse.BooleanOptionalAction, default=True,
                    help="also measure a reader that fetches each window's rows once (see grouped_query_patch)")
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "load_speed.json"))
    args = ap.parse_args()

    from limt_lerobot.dataset_contract import quiet_libraries

    quiet_libraries()
    work = Path(tempfile.mkdtemp(prefix="limt_load_bench_"))
    cache = work / "hf_cache"  # datasets' arrow cache of the parquet files, removed afterwards
    os.environ["HF_DATASETS_CACHE"] = str(cache)
    import datasets

    datasets.config.HF_DATASETS_CACHE = cache
    try:
        root = Path(args.dataset) if args.dataset else build_dataset(work, args.frames)
        ds = open_dataset(root)
        result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                              "loadavg_start": list(os.getloadavg())},
                  "dataset": {"root": str(root) if args.dataset else "(generated)", "frames": len(ds),
                              "episodes": ds.meta.total_episodes,
                              "image_shape": list(ds.meta.features["observation.images.static"]["shape"]),
                              "storage": ds.meta.features["observation.images.static"]["dtype"]},
                  "window": {"frames": H, "keys": list(KEYS)}, "loader": []}
        for w in args.workers:
            r = measure_loader(ds, args.batch_size, args.batches, w)
            result["loader"].append(r)
            print(json.dumps(r))
        if args.grouped_query:
            undo = grouped_query_patch()
            try:
                for w in args.workers:
                    r = {**measure_loader(open_dataset(root), args.batch_size, args.batches, w),
                         "reader": "grouped query (candidate LeRobot fix; not what lerobot-train runs)"}
                    result.setdefault("loader_grouped_query", []).append(r)
                    print(json.dumps(r))
            finally:
                undo()
        if args.train_step_seconds is not None:
            step, why = args.train_step_seconds, "given by --train-step-seconds"
        else:
            step, why = measure_train_step(ds, args.batch_size)
        result["train_step"] = {"seconds": step, "source": why}
        if step is not None:
            for r in result["loader"]:
                r["keeps_up_with_training"] = r["loader_s_per_batch"] <= step if r["num_workers"] > 0 else None
        result["machine"]["loadavg_end"] = list(os.getloadavg())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({"train_step": result["train_step"],
                      "windows_per_s": {r["num_workers"]: r["windows_per_s"] for r in result["loader"]},
                      "windows_per_s_grouped_query": {r["num_workers"]: r["windows_per_s"]
                                                      for r in result.get("loader_grouped_query", [])}}, indent=2))


if __name__ == "__main__":
    main()
