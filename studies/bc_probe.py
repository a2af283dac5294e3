"""What can be cloned from the recorded play data: a probe of the behaviour-cloning lever (issue 5).

An MLP is trained by regression on (observation, task) -> recorded action over the annotated play windows,
from low-dimensional inputs the image policies never see directly: the 7-d proprioception plus the
articulated scene state (drawer, slider, button, switch, lightbulb, LED: the first 6 entries of
``observation.scene_state``) and the oracle task id (one-hot). It is then rolled out in the play table on
the six target tasks. Beside it, the mean-action baseline of the regression.

If this probe succeeds where the image policies do not, the labels are learnable and the gap is in what the
image policies perceive (tokens / conv features) and in the instruction input, not in the data.

    .venv/bin/python studies/bc_probe.py [--train outputs/bench/data/play_train] [--heldout outputs/bench/data/play_heldout]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
SCENE_DIMS = 6  # drawer, slider, button, switch, lightbulb, LED


def load(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{root.name}", root=root)
    d = ds.hf_dataset.select_columns(
        ["observation.state", "observation.scene_state", "observation.task_id", "action"]
    )[:]
    x = torch.cat(
        [torch.stack(d["observation.state"]), torch.stack(d["observation.scene_state"])[:, :SCENE_DIMS]], 1
    )
    return x.float(), torch.stack(d["observation.task_id"]).long().flatten(), torch.stack(d["action"]).float()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", default=str(ROOT / "outputs" / "bench" / "data" / "play_train"))
    ap.add_argument("--heldout", default=str(ROOT / "outputs" / "bench" / "data" / "play_heldout"))
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--episodes", type=int, default=10, help="rollouts per task")
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "bc_probe.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)

    from limt_lerobot.envs.playtable import make_playtable_env
    from limt_lerobot.tasks import scene as S
    from limt_lerobot.tasks.registry import ALL_TASKS, TARGET_TASKS, task_index

    x, tid, a = load(Path(args.train))
    xh, tidh, ah = load(Path(args.heldout))
    mu, sd = x.mean(0), x.std(0).clamp(min=0.05)
    n_tasks = len(ALL_TASKS)

    def features(xs, ts):
        return torch.cat([(xs - mu) / sd, torch.nn.functional.one_hot(ts, n_tasks).float()], 1)

    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1] + n_tasks, 512),
        torch.nn.ELU(),
        torch.nn.Linear(512, 512),
        torch.nn.ELU(),
        torch.nn.Linear(512, 7),
    )
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    feats, feats_h = features(x, tid), features(xh, tidh)
    t0 = time.time()
    for _ in range(args.steps):
        i = torch.randint(len(feats), (256,))
        loss = ((net(feats[i]) - a[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    train_s = time.time() - t0
    with torch.no_grad():
        mse = ((net(feats_h) - ah) ** 2).mean(0)
    base = ((ah - a.mean(0)) ** 2).mean(0)

    success = {}
    for task in TARGET_TASKS:
        env = make_playtable_env(task=task, instruction_split="val")
        ok = 0
        for ep in range(args.episodes):
            obs, _ = env.reset(seed=10_000 + ep)
            for _ in range(50):
                inp = torch.cat(
                    [torch.as_tensor(obs["agent_pos"]), torch.as_tensor(obs["scene_obs"][:SCENE_DIMS])]
                ).float()
                with torch.no_grad():
                    act = net(features(inp[None], torch.tensor([task_index(task)])))[0].clamp(-1, 1).numpy()
                act[-1] = S.gripper_command(act[-1])
                obs, _, _, _, info = env.step(act)
                if info["is_success"]:
                    ok += 1
                    break
        env.close()
        success[task] = ok / args.episodes
    report = {
        "inputs": f"proprio (7) + scene_state[:{SCENE_DIMS}] + one-hot task id",
        "train_frames": len(feats),
        "steps": args.steps,
        "train_s": round(train_s, 1),
        "heldout_action_mse": [round(float(v), 4) for v in mse],
        "mean_action_baseline_mse": [round(float(v), 4) for v in base],
        "success_per_task": success,
        "multi_task_success": float(np.mean(list(success.values()))),
        "episodes_per_task": args.episodes,
        "steps_per_episode": 50,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
