"""How closely each trained policy's action follows the recorded one on the training data (open loop).

A policy that fits the recorded actions but fails in closed loop has a problem in acting (compounding error, a
mismatch between the acting path and the training path); one that does not fit them was pulled off them by its
objective. For each method of an experiment and seed this loads the checkpoint (the pretrained one and the
final one), feeds it frames of the training dataset through the checkpoint's own processors, as
``lerobot-eval`` would feed env observations, and compares the actor's mode with the recorded action: mean
absolute error of the arm dims (0-5), and how often the gripper's sign agrees. Beside them, the per-task mean
action (the open-loop error of a policy that ignores the image).

    .venv/bin/python studies/open_loop_actions.py --config configs/experiments/claim_calvin.json --seed 0 \
        [--frames 512] [--methods "MT-SAC:token,BC control"] [--out results/claim_calvin_open_loop/seed0.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def frames(dataset_root: Path, n: int, seed: int) -> dict:
    """``n`` annotated frames (a task is set), drawn at random: images, state, task ids, texts, actions."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root)
    key = next(k for k in ds.meta.features if k.startswith("observation.images."))
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(ds), size=min(n, len(ds)), replace=False)
    items = [ds[int(i)] for i in sorted(picks)]
    return {
        "image_key": key,
        "images": torch.stack([x[key] for x in items]).float(),
        "state": torch.stack([x["observation.state"] for x in items]).float(),
        "task_id": torch.stack([x["observation.task_id"] for x in items]).long(),
        "task_index": torch.stack([x["task_index"] for x in items]).long(),
        "texts": [x["task"] for x in items],
        "action": torch.stack([x["action"] for x in items]).float(),
    }


def policy_actions(checkpoint: Path, data: dict, batch: int = 64) -> torch.Tensor:
    """The checkpoint's mode actions on ``data``, through its preprocessor and postprocessor."""
    from limt_lerobot.factory import load_policy, make_policy_processors, without_dataset_steps

    policy = load_policy(checkpoint, device="cpu")
    pre, post = make_policy_processors(policy)
    pre = without_dataset_steps(pre)
    policy.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(data["texts"]), batch):
            s = slice(i, i + batch)
            obs = {
                data["image_key"]: data["images"][s],
                "observation.state": data["state"][s],
                "observation.task_id": data["task_id"][s],
                "task_index": data["task_index"][s],
                "task": list(data["texts"][s]),
            }
            policy.reset()
            a = policy.predict_action_chunk(pre(obs))[:, 0]
            out.append(post(a).float().cpu())
    return torch.cat(out)


def scores(pred: torch.Tensor, recorded: torch.Tensor) -> dict:
    arm = (pred[:, :6] - recorded[:, :6]).abs().mean().item()
    grip = (torch.sign(pred[:, 6]) == torch.sign(recorded[:, 6])).float().mean().item()
    return {"arm_mae": arm, "gripper_agree": grip}


def per_task_mean(data: dict) -> torch.Tensor:
    ids, a = data["task_index"].flatten(), data["action"]
    means = {int(t): a[ids == t].mean(0) for t in ids.unique()}
    return torch.stack([means[int(t)] for t in ids])


def checkpoints_of(run_dir: Path) -> dict[str, Path]:
    out = {}
    done = run_dir / "pretrain" / "PRETRAIN_DONE.json"
    if done.is_file():
        out["pretrained"] = (run_dir / "pretrain" / json.loads(done.read_text())["checkpoint"]).resolve()
    online = sorted((run_dir / "online" / "checkpoints").glob("[0-9]*/pretrained_model"))
    if online:
        out["final"] = online[-1]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs/experiments/claim_calvin.json"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=512)
    ap.add_argument("--methods", default=None, help="comma-separated; default: every method with a run here")
    ap.add_argument("--out", default=str(ROOT / "outputs/studies/open_loop_actions.json"))
    args = ap.parse_args()

    from limt_lerobot.runs.experiment.resolve import load_experiment

    torch.set_num_threads(1)
    exp = load_experiment(args.config)
    data = frames(exp.offline, args.frames, args.seed)
    result = {
        "config": str(Path(args.config).resolve().relative_to(ROOT)),
        "seed": args.seed,
        "frames": len(data["texts"]),
        "per_task_mean_action": scores(per_task_mean(data), data["action"]),
        "methods": {},
    }
    names = args.methods.split(",") if args.methods else [m.name for m in exp.methods]
    for name in names:
        for which, ckpt in checkpoints_of(exp.run_dir(exp.method(name), args.seed)).items():
            t0 = time.perf_counter()
            got = scores(policy_actions(ckpt, data), data["action"])
            got["seconds"] = time.perf_counter() - t0
            result["methods"].setdefault(name, {})[which] = got
            print(
                f"{name:14s} {which:10s} arm MAE {got['arm_mae']:.3f}  gripper agrees {got['gripper_agree']:.3f}"
            )
    base = result["per_task_mean_action"]
    print(f"{'per-task mean':25s} arm MAE {base['arm_mae']:.3f}  gripper agrees {base['gripper_agree']:.3f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
