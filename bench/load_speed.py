"""8-frame windows per second through LeRobot's loader, beside a training step of the policy.

    python bench/load_speed.py                               # generate + convert a small dataset, measure
    python bench/load_speed.py --dataset data/calvin_d --batch-size 32 --batches 30
    python bench/load_speed.py --train-step-seconds 0.9      # compare with a known step time

Windows are what offline training reads: ``delta_timestamps`` of 8 frames (H = 8) for the image, the
state, the scene state, the action and the reward, through ``LeRobotDataset`` and a shuffled
``torch.utils.data.DataLoader`` with 0 and 2 worker processes (``loader``).

The training step: ``--train-step-seconds`` gives it; otherwise ``measure_train_step`` times steps of the
LIMT policy of ``configs/cpu.json`` (built through LeRobot's registry, world-model stage, real batches of
the config's batch size from this dataset with the policy's own H + 1-frame windows). ``comparison`` then
sets the windows per second training needs (batch size / step time) beside what the loader provides for
those same windows and batch size, per worker count: ``loading_starves_training`` says whether even the
best loader setting falls short.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import tempfile
from argparse import BooleanOptionalAction
from pathlib import Path

from timing import ROOT, arguments, peak_rss_gb, timed, write_figures

sys.path.insert(0, str(ROOT))

H = 8
KEYS = ("observation.images.static", "observation.state", "observation.scene_state", "action", "next.reward")


def build_dataset(work: Path, frames: int) -> Path:
    from dataset_tools.convert_calvin import convert_calvin
    from dataset_tools.synthetic import make_synthetic_split

    recordings = max(1, frames // 400)
    make_synthetic_split(
        work / "split",
        n_recordings=recordings,
        frames_per_recording=400,
        seed=0,
        compressed=False,
        extra_keys=False,
    )
    out = work / "dataset"
    convert_calvin(work / "split", out, progress=False)
    return out


def open_dataset(root: Path, fps: int = 30):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delta = {k: [i / fps for i in range(H)] for k in KEYS}
    return LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=delta, video_backend="pyav")


def measure_loader(ds, batch_size: int, batches: int, workers: int, warmup: int = 2) -> dict:
    import torch

    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size,
        shuffle=True,
        num_workers=workers,
        drop_last=True,
        persistent_workers=workers > 0,
        generator=torch.Generator().manual_seed(0),
    )
    state = {"loader": loader, "it": iter(loader)}
    del loader  # held by ``state`` only, so that clearing it ends the workers

    def next_batch() -> None:
        try:
            b = next(state["it"])
        except StopIteration:
            state["it"] = iter(state["loader"])
            b = next(state["it"])
        state["shape"] = tuple(b["observation.images.static"].shape)

    dt = sum(timed(next_batch, batches, warmup)["times"])
    n, shape = batches * batch_size, state["shape"]  # drop_last: every batch is full
    state.clear()
    return {
        "num_workers": workers,
        "batch_size": batch_size,
        "batches": batches,
        "seconds": round(dt, 3),
        "windows_per_s": round(n / dt, 1),
        "loader_s_per_batch": round(dt / batches, 4),
        "image_batch_shape": list(shape),
    }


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
            rel = (
                q_idx
                if self._absolute_to_relative_idx is None
                else [self._absolute_to_relative_idx[i] for i in q_idx]
            )
            groups.setdefault(tuple(rel), []).append(key)
        result = {}
        for rel, keys in groups.items():
            rows = self.hf_dataset[list(rel)]
            for key in keys:
                result[key] = torch.stack(rows[key])
        return result

    dr.DatasetReader._query_hf_dataset = _query_hf_dataset
    return lambda: setattr(dr.DatasetReader, "_query_hf_dataset", original)


POLICY_FEATURES = {
    "observation.images.static": ("VISUAL", (3, 64, 64)),
    "observation.state": ("STATE", (7,)),
    "observation.scene_state": ("STATE", (24,)),
    "observation.task_id": ("STATE", (1,)),
}


def cpu_policy(config_path: Path, dataset_stats: dict | None):
    """The LIMT policy of ``config_path`` (``configs/cpu.json``) through LeRobot's registry, as lerobot-train
    builds it: the config's policy fields (draccus-decoded), the dataset's image, state, scene-state and
    task-id inputs, the dataset statistics; ``cache_dataset`` off, so that the policy reads LeRobot's windows,
    the loader this benchmark measures. Returns (policy, config, top-level config dict)."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class

    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()
    top = json.loads(Path(config_path).read_text())
    fields = {k: v for k, v in top["policy"].items() if k != "type"}
    fields.update(device="cpu", cache_dataset=False)
    cfg = draccus.decode(PreTrainedConfig, {"type": top["policy"]["type"], **fields})
    cfg.input_features = {
        k: PolicyFeature(FeatureType[t], shape) for k, (t, shape) in POLICY_FEATURES.items()
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    return get_policy_class(cfg.type)(cfg, dataset_stats=dataset_stats), cfg, top


def measure_train_step(
    root: Path,
    steps: int = 8,
    warmup: int = 1,
    config_path: Path | None = None,
    batch_size: int | None = None,
    seed: int = 0,
) -> tuple[float | None, dict]:
    """Seconds per LIMT training step of ``configs/cpu.json`` in the world-model stage, on real batches.

    The policy is built as ``cpu_policy`` does and put in stage 1 (``train_step`` = ``tokenizer_steps``:
    tokenizer + world model + relabeling, the offline stage with the most work per step); batches of the
    config's ``batch_size`` come from ``LeRobotDataset`` with the policy's own windows (LeRobot's
    ``resolve_delta_timestamps``: H + 1 frames) and go through the policy's pre-processor. Each timed step
    is lerobot-train's: forward, backward, gradient clipping, optimiser step, ``update()``. The batches
    are loaded before the clock starts, so this is the step alone. ``steps`` should cover the perceptual
    (LPIPS) loss's period (``perceptual_every``, 8 in the cpu config). Returns (seconds, details) or
    (None, {"why": ...}) when the policy cannot be built here.
    """
    config_path = Path(config_path or ROOT / "configs" / "cpu.json")
    try:
        import torch
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        import lerobot_policy_limt  # noqa: F401
        from limt_lerobot.factory import make_policy_processors
    except ImportError as exc:
        return None, {"why": f"the LIMT policy does not import ({exc})"}
    if not config_path.is_file():
        return None, {"why": f"{config_path} not found"}
    torch.manual_seed(seed)
    plain = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
    policy, cfg, top = cpu_policy(config_path, plain.meta.stats)
    bs = int(batch_size or top.get("batch_size", 8))
    delta = resolve_delta_timestamps(cfg, plain.meta)
    ds = LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=delta, video_backend="pyav")
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=bs,
        shuffle=True,
        drop_last=True,
        num_workers=0,
        generator=torch.Generator().manual_seed(seed),
    )
    it = iter(loader)
    batches = []
    for _ in range(warmup + steps):
        try:
            batches.append(next(it))
        except StopIteration:
            it = iter(loader)
            batches.append(next(it))
    pre, _ = make_policy_processors(policy, dataset_stats=plain.meta.stats)
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    policy.train_step.fill_(cfg.tokenizer_steps)  # the world-model stage
    policy.train()
    stages, queue = set(), iter(batches)

    def train_step() -> None:
        loss, metrics = policy.forward(pre(next(queue)))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
        opt.step()
        policy.update()
        stages.add(int(metrics["stage"]))

    times = timed(train_step, steps, warmup)["times"]
    step = sum(times) / len(times)  # the mean: it covers the perceptual loss's period
    frames = len(delta[next(iter(delta))]) if delta else 1
    return step, {
        "source": f"measured: {config_path.relative_to(ROOT) if config_path.is_relative_to(ROOT) else config_path}, "
        "world-model stage, forward + backward + clip + optimiser step + update()",
        "batch_size": bs,
        "window_frames": frames,
        "steps_timed": len(times),
        "warmup_steps": warmup,
        "stages": sorted(stages),
        "step_s_min": round(min(times), 4),
        "step_s_max": round(max(times), 4),
        "torch_threads": torch.get_num_threads(),
        "windows_per_s_needed": round(bs / step, 2),
    }


def main() -> None:
    ap = arguments(__doc__, "load_speed")
    ap.add_argument("--dataset", default=None, help="a converted dataset (default: generate ~2,400 frames)")
    ap.add_argument("--frames", type=int, default=2400, help="frames of the generated dataset")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument(
        "--train-step-seconds",
        type=float,
        default=None,
        help="seconds per training step to compare with (default: measure it if the policy imports)",
    )
    ap.add_argument(
        "--config", default=None, help="the lerobot-train config of the policy (default configs/cpu.json)"
    )
    ap.add_argument(
        "--train-steps", type=int, default=8, help="training steps timed (after one warm-up step)"
    )
    ap.add_argument("--train-batch-size", type=int, default=None, help="default: the config's batch_size")
    ap.add_argument(
        "--grouped-query",
        action=BooleanOptionalAction,
        default=True,
        help="also measure a reader that fetches each window's rows once (see grouped_query_patch)",
    )
    args = ap.parse_args()

    from limt_lerobot.data import quiet_libraries

    quiet_libraries()
    work = Path(tempfile.mkdtemp(prefix="limt_load_bench_"))
    cache = work / "hf_cache"  # datasets' arrow cache of the parquet files, removed afterwards
    os.environ["HF_DATASETS_CACHE"] = str(cache)
    import datasets

    datasets.config.HF_DATASETS_CACHE = cache
    try:
        root = Path(args.dataset) if args.dataset else build_dataset(work, args.frames)
        ds = open_dataset(root)
        result = {
            "machine": {
                "cpus": os.cpu_count(),
                "python": platform.python_version(),
                "loadavg_start": list(os.getloadavg()),
            },
            "dataset": {
                "root": str(root) if args.dataset else "(generated)",
                "frames": len(ds),
                "episodes": ds.meta.total_episodes,
                "image_shape": list(ds.meta.features["observation.images.static"]["shape"]),
                "storage": ds.meta.features["observation.images.static"]["dtype"],
            },
            "window": {"frames": H, "keys": list(KEYS)},
            "loader": [],
        }
        for w in args.workers:
            r = measure_loader(ds, args.batch_size, args.batches, w)
            result["loader"].append(r)
            print(json.dumps(r))
        if args.grouped_query:
            undo = grouped_query_patch()
            try:
                for w in args.workers:
                    r = {
                        **measure_loader(open_dataset(root), args.batch_size, args.batches, w),
                        "reader": "grouped query (candidate LeRobot fix; not what lerobot-train runs)",
                    }
                    result.setdefault("loader_grouped_query", []).append(r)
                    print(json.dumps(r))
            finally:
                undo()
        if args.train_step_seconds is not None:
            step, detail = (
                args.train_step_seconds,
                {"source": "given by --train-step-seconds", "batch_size": args.train_batch_size or 8},
            )
            detail["windows_per_s_needed"] = round(detail["batch_size"] / step, 2)
        else:
            step, detail = measure_train_step(
                root, steps=args.train_steps, config_path=args.config, batch_size=args.train_batch_size
            )
        result["train_step"] = {"seconds": None if step is None else round(step, 4), **detail}
        if step is not None:
            result["comparison"] = compare(root, result, args)
            for row in result["comparison"]["rows"]:
                print(json.dumps(row))
        result["machine"]["loadavg_end"] = list(os.getloadavg())
        result["peak_rss_gb"] = round(peak_rss_gb(), 2)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(
        json.dumps(
            {
                "train_step": result["train_step"],
                "windows_per_s": {r["num_workers"]: r["windows_per_s"] for r in result["loader"]},
                "windows_per_s_grouped_query": {
                    r["num_workers"]: r["windows_per_s"] for r in result.get("loader_grouped_query", [])
                },
                "comparison": result.get("comparison", {}).get("summary"),
                "peak_rss_gb": result["peak_rss_gb"],
            },
            indent=2,
        )
    )
    write_figures("load_speed", result, args.out)


def compare(root: Path, result: dict, args) -> dict:
    """Windows per second the training step needs against what the loader gives, for the loader as
    lerobot-train runs it for this policy: the policy's own windows (H + 1 frames of every windowed key)
    at the training batch size, with each ``--workers`` count. Measured with nothing else running, so a
    loader with workers also competes with training for the same cores: headroom below ~2 on a 2-core
    machine means loading will slow training down."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    needed = result["train_step"]["windows_per_s_needed"]
    bs = result["train_step"]["batch_size"]
    plain = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
    try:
        _, cfg, _ = cpu_policy(Path(args.config or ROOT / "configs" / "cpu.json"), plain.meta.stats)
        delta = resolve_delta_timestamps(cfg, plain.meta)
    except Exception:  # noqa: BLE001 - a given step time without the policy: the bench's own windows
        delta = {k: [i / plain.meta.fps for i in range(H)] for k in KEYS}
    rows = []
    for w in args.workers:
        ds = LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=delta, video_backend="pyav")
        r = measure_loader(ds, bs, max(args.batches, 10), w)
        provided = r["windows_per_s"]
        rows.append(
            {
                "num_workers": w,
                "window_frames": len(next(iter(delta.values()))),
                "batch_size": bs,
                "windows_per_s_provided": provided,
                "windows_per_s_needed": needed,
                "headroom": round(provided / needed, 2),
                "keeps_up_with_training": provided >= needed,
            }
        )
        del ds
    best = max(rows, key=lambda r: r["windows_per_s_provided"])
    return {
        "rows": rows,
        "summary": {
            "train_step_s": result["train_step"]["seconds"],
            "windows_per_s_needed": needed,
            "windows_per_s_provided": {r["num_workers"]: r["windows_per_s_provided"] for r in rows},
            "loading_starves_training": not best["keeps_up_with_training"],
            "note": "provided is measured alone; with loader workers and training sharing 2 cores, "
            "a headroom near 1 still slows training",
        },
    }


if __name__ == "__main__":
    main()
