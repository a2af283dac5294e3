"""The online phase's mechanics: buffer cap and crash safety, p_online, quarter priorities, the batch format
LIMT trains on online, one tiny epoch of ``limt train-online`` end to end, and kill-and-resume.

Everything is tiny: a LIMT with a few thousand parameters and integer task ids (no MiniLM, no VGG), two
target tasks, rollouts of a few steps, one or two updates per epoch.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from factories import ONLINE_HORIZON as HORIZON
from factories import ONLINE_T as T
from factories import ONLINE_TASKS as TASKS
from factories import as_episodes, make_tiny_policy, random_rollouts

from limt_lerobot.online.buffer import OnlineBuffer
from limt_lerobot.online.sampling import (
    MixtureSampler,
    open_offline_dataset,
    p_online,
    quarter_groups,
    quarter_probabilities,
    stochastic_round,
)
from limt_lerobot.tasks.registry import ALL_TASKS, get_task, task_index
from limt_lerobot.tasks.rewards import reward_np

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def rollouts():
    return random_rollouts()


@pytest.fixture(scope="module")
def offline_root(tmp_path_factory, rollouts):
    """A small LeRobot dataset in the data contract (random rollouts of the two tasks): the "D_filtered"."""
    buf = OnlineBuffer(tmp_path_factory.mktemp("offline") / "buf", n_max=100)
    return buf.append(as_episodes(rollouts)).root


# ------------------------------------------------------------------------------------------------ sampling math
def test_p_online():
    assert p_online(0, 5000, 0.5) == 0.0
    assert p_online(2500, 5000, 0.5) == pytest.approx(0.25)
    assert p_online(5000, 5000, 0.5) == pytest.approx(0.5)
    assert p_online(9000, 5000, 0.5) == pytest.approx(0.5)  # |D_online| never exceeds n_max
    with pytest.raises(ValueError):
        p_online(1, 0, 0.5)
    with pytest.raises(ValueError):
        p_online(1, 10, 1.5)


def test_quarter_priorities():
    n = 100
    p = quarter_probabilities(n)
    half, q3, q4 = quarter_groups(n)
    assert p.sum() == pytest.approx(1.0)
    assert p[half.start : half.stop].sum() == pytest.approx(0.25)
    assert p[q3.start : q3.stop].sum() == pytest.approx(0.25)
    assert p[q4.start : q4.stop].sum() == pytest.approx(0.5)
    for g in (half, q3, q4):  # uniform within each group
        assert np.ptp(p[g.start : g.stop]) == pytest.approx(0.0)
    draws = np.random.default_rng(0).choice(n, size=40_000, p=p)
    assert np.mean(draws >= 75) == pytest.approx(0.5, abs=0.01)
    assert np.mean((draws >= 50) & (draws < 75)) == pytest.approx(0.25, abs=0.01)
    assert np.mean(draws < 50) == pytest.approx(0.25, abs=0.01)
    for k in (1, 2, 3, 5):  # tiny buffers: empty groups hand their share to the others
        pk = quarter_probabilities(k)
        assert pk.sum() == pytest.approx(1.0) and (pk > 0).all()
    assert quarter_probabilities(1)[0] == 1.0


# ------------------------------------------------------------------------------------------------ the buffer
def test_buffer_cap_keeps_newest_and_survives_kills(tmp_path, rollouts):
    root = tmp_path / "buf"
    buf = OnlineBuffer(root, n_max=6)
    eps = as_episodes(rollouts)  # 4 episodes per append
    for epoch in (1, 2, 3):
        buf.append(eps, tag={"epoch": epoch})
    # newest 6 of 12: chunk 3 whole, the last two of chunk 2; chunk 1 deleted
    assert buf.num_episodes == 6
    assert [(c.seq, first) for c, first in buf.live_chunks()] == [(2, 2), (3, 0)]
    assert sorted(p.name for p in (root / "chunks").iterdir()) == ["000002", "000003"]
    assert [(e.chunk, e.episode) for e in buf.live_episodes()] == [
        (2, 2),
        (2, 3),
        (3, 0),
        (3, 1),
        (3, 2),
        (3, 3),
    ]
    assert buf.latest_tag() == {"epoch": 3}
    summary = json.loads((root / "buffer.json").read_text())
    assert summary["episodes"] == 6 and [c["seq"] for c in summary["chunks"]] == [2, 3]

    # what a kill can leave behind: a chunk half written by a dead process, a dead chunk not yet deleted
    (root / ".tmp-000009-999999999").mkdir()
    (root / ".tmp-000009-999999999" / "junk").write_text("x")
    shutil.copytree(root / "chunks" / "000002", root / "chunks" / "000001")
    again = OnlineBuffer(root, n_max=6)
    assert [(e.chunk, e.episode) for e in again.live_episodes()] == [
        (e.chunk, e.episode) for e in buf.live_episodes()
    ]
    assert not (root / ".tmp-000009-999999999").exists() and not (root / "chunks" / "000001").exists()

    # a chunk renamed into place is complete, so a broken one was changed by something else: say so
    (root / "chunks" / "000007").mkdir()
    with pytest.raises(RuntimeError, match="chunk 000007 does not read"):
        OnlineBuffer(root, n_max=6)
    shutil.rmtree(root / "chunks" / "000007")

    # the live episodes as one LeRobot dataset (LeRobot's aggregate_datasets; the partly dead chunk trimmed)
    from limt_lerobot.data import episode_table, validate_dataset

    exported = buf.export(tmp_path / "exported")
    assert validate_dataset(exported, expect_episodes=6)["kind"] == "online"
    live_tasks = [e.task for e in buf.live_episodes()]
    assert [r["task_name"] for r in episode_table(exported)] == live_tasks
    assert [
        e["task"] for e in json.loads((exported / "meta" / "limt.json").read_text())["episodes"]
    ] == live_tasks

    # a smaller cap applies at once
    small = OnlineBuffer(root, n_max=3)
    assert small.num_episodes == 3 and [c.seq for c, _ in small.live_chunks()] == [3]

    # an append that fails leaves nothing behind
    bad = as_episodes(rollouts[:1])
    bad[0].actions = bad[0].actions[:-1]
    with pytest.raises(ValueError, match=r"episode 0 \(open_drawer\)"):
        small.append(bad)
    assert sorted(p.name for p in root.iterdir() if p.name.startswith(".tmp")) == []


def test_buffer_episodes_follow_the_data_contract(offline_root, rollouts):
    from limt_lerobot.data import read_columns, validate_dataset

    summary = validate_dataset(offline_root)
    assert summary["episodes"] == len(rollouts) and summary["kind"] == "online"
    cols = read_columns(
        offline_root,
        [
            "episode_index",
            "observation.state",
            "observation.scene_state",
            "observation.task_id",
            "action",
            "next.reward",
            "next.done",
            "task_index",
        ],
    )
    meta = json.loads((offline_root / "meta" / "limt.json").read_text())
    for e, r in enumerate(rollouts):
        sel = cols["episode_index"] == e
        st, sc = cols["observation.state"][sel], cols["observation.scene_state"][sel]
        np.testing.assert_allclose(st, r.robot_obs[:, :7], rtol=1e-6)
        nst, nsc = np.concatenate([st[1:], st[-1:]]), np.concatenate([sc[1:], sc[-1:]])
        np.testing.assert_allclose(
            cols["next.reward"][sel].reshape(-1),
            reward_np(task_index(r.task), nst, nsc, sc),
            rtol=1e-5,
            atol=1e-6,
        )
        assert set(cols["observation.task_id"][sel].reshape(-1).tolist()) == {ALL_TASKS.index(r.task)}
        assert cols["next.done"][sel].reshape(-1).tolist() == [False] * (T - 1) + [True]
        assert set(np.unique(cols["action"][sel][:, 6]).tolist()) <= {-1.0, 1.0}
        assert meta["episodes"][e]["task"] == r.task and meta["episodes"][e]["instruction"] == r.instruction
        assert r.instruction in get_task(r.task).train_instructions  # collection uses training instructions


# ------------------------------------------------------------------------------------------------ batches
def test_mixture_batches_train_limt_online(tmp_path, offline_root, rollouts):
    from limt_lerobot.factory import make_policy_processors

    policy = make_tiny_policy(critic_update_interval=1)
    cfg = policy.config
    cfg.online = True
    buf = OnlineBuffer(tmp_path / "buf", n_max=8)
    for epoch in (1, 2):
        buf.append(as_episodes(rollouts), tag={"epoch": epoch})
    offline = open_offline_dataset(offline_root, cfg)
    sampler = MixtureSampler(offline, buf, cfg, p_max=0.5, seed=0)
    assert sampler.p_online == pytest.approx(0.5)

    # quarter priorities over the 8 live episodes (oldest first): 25 % from 0-3, 25 % from 4-5, 50 % from 6-7
    draws = sampler.sample_online_episodes(20_000)
    assert np.mean(draws >= 6) == pytest.approx(0.5, abs=0.015)
    assert np.mean((draws >= 4) & (draws < 6)) == pytest.approx(0.25, abs=0.015)

    # B * p_online online samples per batch, stochastically rounded (unbiased)
    rng = np.random.default_rng(0)
    assert np.mean([stochastic_round(6 * 0.0125, rng) for _ in range(40_000)]) == pytest.approx(
        0.075, abs=0.006
    )
    B, H1 = 4, HORIZON + 1
    batch = sampler.sample(B)
    assert sampler.last_online == 2
    assert batch["observation.images.static"].shape == (B, H1, 3, 64, 64)
    assert batch["observation.images.static"].dtype == torch.float32
    assert (
        0.0 <= float(batch["observation.images.static"].min())
        and float(batch["observation.images.static"].max()) <= 1.0
    )
    assert batch["observation.state"].shape == (B, H1, 7) and batch["observation.scene_state"].shape == (
        B,
        H1,
        24,
    )
    assert batch["action"].shape == (B, H1, 7) and batch["next.reward"].shape == (B, H1)
    assert (
        batch["observation.task_id"].shape[:2] == (B, H1)
        and batch["observation.task_id"].dtype == torch.int64
    )
    assert len(batch["task"]) == B and all(isinstance(t, str) for t in batch["task"])
    # padding only at the end of a window, and only where the window runs past its episode
    for _ in range(10):
        pad = sampler.sample(B)["observation.state_is_pad"].numpy()
        assert (np.diff(pad.astype(int), axis=1) >= 0).all()
        assert not pad[:, 0].any()

    pre, _ = make_policy_processors(policy)
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    step0, updates0 = int(policy.train_step), int(policy.actor_critic.num_updates)
    target = [p.detach().clone() for p in policy.actor_critic.target_critic.parameters()]
    policy.train()
    loss, metrics = policy.forward(pre(batch))
    assert torch.isfinite(loss) and metrics["stage"] == 4.0
    assert {"tok_loss", "wm_loss", "ac_loss"} <= set(metrics)
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
    opt.step()
    policy.update()
    assert int(policy.train_step) == step0 + 1 and int(policy.actor_critic.num_updates) == updates0 + 1
    # the target critic was refreshed (critic_update_interval = 1 here) to the trained critic
    now = list(policy.actor_critic.target_critic.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(target, now))


def test_in_memory_mixture_gives_the_disk_batches_and_the_same_online_loss(tmp_path, offline_root, rollouts):
    """``in_memory`` (the online phase with ``cache_dataset``): the same windows as reading them from disk, for the
    same draws, online chunks included; the frames are named, and the policy's loss with cached tokens is the same."""
    from limt_lerobot.data.frame_memory import FRAME_ID_KEY
    from limt_lerobot.factory import make_policy_processors
    from limt_lerobot.online.sampling import with_sampler_keys

    policy = make_tiny_policy(bc_weight=1.0, online_frozen=("tokenizer", "world_model"))
    cfg = policy.config
    cfg.online = True
    buf = OnlineBuffer(tmp_path / "buf", n_max=8)
    for epoch in (1, 2):
        buf.append(as_episodes(rollouts), tag={"epoch": epoch})
    disk = MixtureSampler(open_offline_dataset(offline_root, cfg), buf, cfg, p_max=0.5, seed=3)
    mem = MixtureSampler(open_offline_dataset(offline_root, cfg), buf, cfg, p_max=0.5, seed=3, in_memory=True)
    pre, _ = make_policy_processors(policy)
    policy.train()
    seen: dict[int, torch.Tensor] = {}
    for i in range(6):
        a, b = disk.sample(5), mem.sample(5)
        assert disk.last_online == mem.last_online
        assert set(a) <= set(b) and set(b) - set(a) == {FRAME_ID_KEY}
        for k in a:
            if isinstance(a[k], torch.Tensor):
                assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
            else:
                assert a[k] == b[k], k
        # one id, one frame, across batches and sources
        ids, images = b[FRAME_ID_KEY].reshape(-1), b["observation.images.static"].flatten(0, 1)
        for j, fid in enumerate(ids.tolist()):
            assert torch.equal(seen.setdefault(fid, images[j]), images[j])
        losses = []
        for batch, raw in ((a, a), (b, b), (b, b)):  # the second in-memory batch reads its tokens back
            torch.manual_seed(i)
            random.seed(i)
            losses.append(policy.forward(with_sampler_keys(pre(dict(batch)), raw))[0].item())
        assert (
            losses[0]
            == pytest.approx(losses[1], rel=1e-5, abs=1e-6)
            == pytest.approx(losses[2], rel=1e-5, abs=1e-6)
        )
    assert mem.last_online > 0 or disk.p_online > 0
    assert policy.token_cache.tokens is not None


def test_collection_samples_actions_evaluation_takes_the_mode():
    """The policy hook the loop collects with: ``select_action(batch, sample=True)``; the default is unchanged."""
    policy = make_tiny_policy()
    policy.eval()
    obs = {
        "observation.images.static": torch.rand(2, 3, 64, 64),
        "observation.state": torch.randn(2, 7),
        "task": [get_task(t).val_instruction for t in TASKS],
    }

    def act(**kw):
        policy.reset()
        return policy.select_action(obs, **kw)

    assert torch.equal(act(), act())
    a, b = act(sample=True), act(sample=True)
    assert not torch.equal(a, b) and a.shape == (2, 7)
    assert set(a[:, 6].tolist()) <= {-1.0, 1.0}


# ------------------------------------------------------------------------------------------------ the command
def _cli_args(ckpt: Path, data: Path, out: Path, epochs: int, steps: int = 1, extra=()) -> list[str]:
    return [
        "train-online",
        f"--policy.path={ckpt}",
        "--env.type=limt_playtable",
        f"--dataset.root={data}",
        f"--tasks=[{','.join(TASKS)}]",
        "--n_rollout=2",
        "--episode_steps=4",
        f"--epochs={epochs}",
        f"--steps_per_epoch={steps}",
        "--batch_size=2",
        "--eval_episodes=1",
        "--envs_per_task=1",
        "--eval_steps=3",
        "--torch_threads=1",
        "--progress=false",
        f"--output_dir={out}",
        *extra,
    ]


@pytest.fixture(scope="module")
def one_epoch_run(tmp_path_factory, tiny_ckpt, offline_root):
    from limt_lerobot import cli

    out = tmp_path_factory.mktemp("run") / "online"
    t0 = time.perf_counter()
    assert cli.main(_cli_args(tiny_ckpt, offline_root, out, epochs=1)) == 0
    return out, time.perf_counter() - t0


def test_train_online_one_epoch_end_to_end(one_epoch_run):
    from limt_lerobot.factory import load_policy

    out, seconds = one_epoch_run
    doc = json.loads((out / "metrics.json").read_text())
    assert [h["epoch"] for h in doc["history"]] == [0, 1]
    ev = doc["history"][1]["eval"]
    assert set(ev["per_task"]) == set(TASKS) and ev["split"] == "val" and ev["episodes_per_task"] == 1
    assert ev["multi_task"] == pytest.approx(np.mean(list(ev["per_task"].values())))
    assert set(doc["random_baseline"]["per_task"]) == set(TASKS)
    h1 = doc["history"][1]
    assert h1["buffer_episodes"] == 2 and h1["step"] == 1 and h1["p_online"] == pytest.approx(0.5 * 2 / 5000)
    assert np.isfinite(h1["train"]["loss"])
    assert (out / "success_curves.png").stat().st_size > 1000
    # LeRobot's checkpoint layout, one per epoch, `last` -> the newest
    ck = out / "checkpoints"
    assert sorted(p.name for p in ck.iterdir() if not p.name.startswith(".")) == ["000000", "000001", "last"]
    assert (ck / "last").is_symlink() and (ck / "last").resolve().name == "000001"
    for f in (
        "pretrained_model/config.json",
        "pretrained_model/model.safetensors",
        "pretrained_model/policy_preprocessor.json",
        "training_state/optimizer_state.safetensors",
        "training_state/optimizer_param_groups.json",
        "training_state/rng_state.safetensors",
        "training_state/training_step.json",
        "training_state/loop_state.json",
    ):
        assert (ck / "last" / f).is_file(), f
    assert json.loads((ck / "last" / "training_state" / "training_step.json").read_text())["step"] == 1
    policy = load_policy(ck / "last" / "pretrained_model")
    # the loop's settings are the run's config, not the policy's
    assert policy.config.online and not hasattr(policy.config, "n_rollout")
    run_cfg = json.loads((out / "train_online_config.json").read_text())
    assert run_cfg["n_rollout"] == 2 and run_cfg["episode_steps"] == 4
    buf = OnlineBuffer(out / "online_buffer", n_max=5000)
    assert buf.num_episodes == 2 and buf.latest_tag()["epoch"] == 1
    assert sorted(buf.chunks()[0].tasks) == sorted(TASKS)  # 2 rollouts spread over 2 tasks: one each
    print(f"one tiny epoch end to end: {seconds:.1f}s")


def _wait_for(proc, path: Path, cond, timeout: float) -> dict:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            raise AssertionError(
                f"train-online exited (rc {proc.returncode}) before the kill point:\n"
                + proc.stdout.read().decode(errors="replace")[-3000:]
            )
        with_state = None
        try:
            with_state = json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            pass
        if with_state is not None and cond(with_state):
            return with_state
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"no kill point within {timeout}s")


def test_kill_and_resume(tmp_path, one_epoch_run, tiny_ckpt, offline_root):
    from limt_lerobot import cli

    src, _ = one_epoch_run
    out = tmp_path / "online"
    shutil.copytree(src, out, symlinks=True)
    before = json.loads((out / "metrics.json").read_text())["history"]
    chunk1 = OnlineBuffer(out / "online_buffer", n_max=5000).chunks()[0]
    chunk1_files = sorted(p.relative_to(chunk1.root).as_posix() for p in chunk1.root.rglob("*"))

    # continue to epoch 2 in a subprocess and SIGKILL it at a random point of that epoch
    rng = random.Random()
    phase = os.environ.get("LIMT_TEST_KILL_PHASE") or rng.choice(["collect", "train"])
    delay = rng.uniform(0.0, 0.3)
    print(f"killing during epoch 2, phase {phase!r}, {delay:.2f}s in")
    env = {**os.environ, "TQDM_DISABLE": "1", "HF_DATASETS_DISABLE_PROGRESS_BARS": "1"}
    # enough updates that the kill lands inside the train phase (2 tiny updates could end within the delay)
    steps = 25
    args = _cli_args(tiny_ckpt, offline_root, out, epochs=2, steps=steps, extra=["--resume=true"])
    proc = subprocess.Popen(
        [sys.executable, "-m", "limt_lerobot.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        _wait_for(
            proc,
            out / "progress.json",
            lambda s: s.get("epoch") == 2 and s.get("phase") == phase and s.get("pid") == proc.pid,
            300,
        )
        time.sleep(delay)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed_in = json.loads((out / "progress.json").read_text())
    assert killed_in["epoch"] == 2 and killed_in["phase"] in ("collect", "train"), killed_in
    buf = OnlineBuffer(out / "online_buffer", n_max=5000)
    collected = [c.seq for c in buf.chunks() if c.tag.get("epoch") == 2]
    assert (out / "checkpoints" / "last").resolve().name == "000001"  # epoch 2 never reached its checkpoint

    # resume: the same command
    assert (
        cli.main(_cli_args(tiny_ckpt, offline_root, out, epochs=2, steps=steps, extra=["--resume=true"])) == 0
    )
    doc = json.loads((out / "metrics.json").read_text())
    assert [h["epoch"] for h in doc["history"]] == [0, 1, 2]
    assert doc["history"][:2] == before  # epochs 0 and 1 were not redone
    last = (out / "checkpoints" / "last").resolve()
    assert last.name == f"{1 + steps:06d}"  # checkpoints are named by update
    assert json.loads((last / "training_state" / "training_step.json").read_text())["step"] == 1 + steps
    assert json.loads((last / "training_state" / "loop_state.json").read_text())["epoch"] == 2
    # no episode lost, none collected twice: epoch 1's chunk untouched, exactly one chunk of epoch 2
    buf = OnlineBuffer(out / "online_buffer", n_max=5000)
    assert [c.tag["epoch"] for c in buf.chunks()] == [1, 2] and buf.num_episodes == 4
    assert buf.chunks()[0].seq == chunk1.seq
    assert sorted(p.relative_to(chunk1.root).as_posix() for p in chunk1.root.rglob("*")) == chunk1_files
    if collected:  # killed after the rollouts were committed: they were kept, not collected again
        assert [c.seq for c in buf.chunks() if c.tag["epoch"] == 2] == collected
    leftovers = [p for p in (out / "online_buffer").glob(".tmp-*")] + [
        p for p in (out / "checkpoints").glob(".tmp-*")
    ]
    assert leftovers == []
    assert doc["history"][2]["buffer_episodes"] == 4 and np.isfinite(doc["history"][2]["train"]["loss"])
    # the env steps of epoch 2 are counted whether its rollouts were kept or collected after the resume
    assert doc["history"][2]["times"]["rollout_env_steps"] == sum(buf.chunks()[1].lengths) > 0


def test_online_imitation_mask_and_frozen_modules(tmp_path, offline_root, rollouts):
    """Online rollouts are imitated only before their success; online_frozen keeps tokenizer and world model fixed."""
    from limt_lerobot.data.keys import IMITATE_KEY
    from limt_lerobot.factory import make_policy_processors

    policy = make_tiny_policy(bc_weight=1.0, online_frozen=("tokenizer", "world_model"))
    cfg = policy.config
    cfg.online = True
    eps = as_episodes(rollouts)
    eps[0].success, eps[0].info["success_step"] = True, 5  # its task held after 5 actions
    for e in eps[1:]:
        e.success = False
    buf = OnlineBuffer(tmp_path / "buf", n_max=8)
    buf.append(eps, tag={"epoch": 1})
    sampler = MixtureSampler(open_offline_dataset(offline_root, cfg), buf, cfg, p_max=0.5, seed=0)
    src = sampler._online[0]
    assert src.imitate_until.tolist() == [5] + [0] * (len(eps) - 1)
    for _ in range(20):
        item = sampler._window(src, 0)
        first = int(item["frame_index"])
        assert item[IMITATE_KEY].tolist() == [first + j < 5 for j in range(HORIZON + 1)]
        assert not sampler._window(src, 1)[IMITATE_KEY].any()
        assert sampler._window(sampler.offline, 0)[IMITATE_KEY].all()

    # a batch of failed rollouts only: nothing to imitate, and only the actor-critic gets gradients
    pre, _ = make_policy_processors(policy)
    from limt_lerobot.online.sampling import collate, with_sampler_keys

    batch = collate([sampler._window(src, 1) for _ in range(3)])
    policy.train()
    loss, metrics = policy.forward(with_sampler_keys(pre(batch), batch))
    assert metrics["bc_frames"] == 0.0 and "tok_loss" not in metrics and "wm_loss" not in metrics
    loss.backward()
    assert all(p.grad is None for p in policy.tokenizer.parameters())
    assert all(p.grad is None for p in policy.world_model.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.actor_critic.parameters())
    policy.zero_grad(set_to_none=True)
    batch = collate([sampler._window(src, 0) for _ in range(3)])
    _, metrics = policy.forward(with_sampler_keys(pre(batch), batch))
    assert metrics["bc_frames"] == float(batch[IMITATE_KEY].sum()) > 0


def test_lr_scheduler_decays_and_resumes(tmp_path, tiny_ckpt, offline_root):
    """--scheduler (LeRobot's LRSchedulerConfig) scales the rates over epochs x steps_per_epoch updates, its
    state is in each checkpoint's training_state and a resumed run continues the schedule."""
    from limt_lerobot import cli

    out = tmp_path / "online"
    sched = ["--scheduler.type=cosine_annealing_with_warmup", "--scheduler.num_warmup_steps=0"]
    assert cli.main(_cli_args(tiny_ckpt, offline_root, out, epochs=2, steps=2, extra=sched)) == 0
    hist = json.loads((out / "metrics.json").read_text())["history"]
    scales = [h["train"]["lr_scale"] for h in hist[1:]]
    # cosine over 4 updates: scales 1, 0.854 in epoch 1 and 0.5, 0.146 in epoch 2
    assert scales == pytest.approx([(1 + 0.8536) / 2, (0.5 + 0.1464) / 2], abs=1e-3)
    state = out / "checkpoints" / "last" / "training_state" / "scheduler_state.json"
    assert json.loads(state.read_text())["last_epoch"] == 4
    assert (
        cli.main(_cli_args(tiny_ckpt, offline_root, out, epochs=3, steps=2, extra=[*sched, "--resume=true"]))
        == 0
    )
    assert json.loads(state.read_text())["last_epoch"] == 6  # continued from 4, not restarted


def _wandb_logged(run_dir: Path) -> dict:
    """The last value of every key an offline W&B run logged (its run-*.wandb records, read with wandb's reader)."""
    from wandb.proto import wandb_internal_pb2 as pb
    from wandb.sdk.internal import datastore

    out = {}
    for f in sorted(run_dir.glob("run-*.wandb")):
        ds = datastore.DataStore()
        ds.open_for_scan(str(f))
        while (data := ds.scan_data()) is not None:
            rec = pb.Record()
            rec.ParseFromString(data)
            if rec.WhichOneof("record_type") == "history":
                out.update(
                    {it.key or "/".join(it.nested_key): json.loads(it.value_json) for it in rec.history.item}
                )
    return out


def test_wandb_logs_losses_success_p_online_and_env_steps(tmp_path, tiny_ckpt, offline_root, monkeypatch):
    """--wandb.enable=true (LeRobot's fields) with WANDB_MODE=offline: the run directory under OUTPUT/wandb holds
    the logged keys (every update's losses; per epoch success per task and per instruction, p_online, env
    steps), and a resumed run logs to the same W&B run id."""
    from limt_lerobot import cli

    monkeypatch.setenv("WANDB_MODE", "offline")
    out = tmp_path / "online"
    extra = ["--wandb.enable=true", "--wandb.project=limt-test", "--wandb.mode=offline"]
    assert cli.main(_cli_args(tiny_ckpt, offline_root, out, epochs=1, steps=2, extra=extra)) == 0
    run_id = (out / "wandb_run_id").read_text().strip()
    runs = sorted((out / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and runs[0].name.endswith(run_id)
    logged = _wandb_logged(runs[0])
    for key in (
        "train/loss",
        "train/ac_loss",
        "p_online",
        "env_steps",
        "buffer_episodes",
        "eval/val/multi_task",
    ):
        assert key in logged, (key, sorted(logged))
    assert {f"eval/val/{t}" for t in TASKS} <= set(logged) and logged[
        "env_steps"
    ] == 8  # 2 rollouts x 4 steps
    assert any(k.startswith("eval/val/by_instruction/") for k in logged)
    assert any(k.startswith("rollout_success/") for k in logged) and logged["_step"] == 2
    resumed = [*extra, "--resume=true"]
    assert cli.main(_cli_args(tiny_ckpt, offline_root, out, epochs=2, steps=2, extra=resumed)) == 0
    runs = sorted((out / "wandb").glob("offline-run-*"))
    assert all(r.name.endswith(run_id) for r in runs) and len(runs) == 2
    again = _wandb_logged(runs[-1])
    assert again["env_steps"] == 16 and again["epoch"] == 2 and again["_step"] == 4


def test_a_resume_keeps_the_runs_loop_settings(tmp_path, one_epoch_run, tiny_ckpt, offline_root):
    """The checkpoint holds the policy, the run's config file its loop: a resume that asks for another rollout
    length (as the defaults would, when the flags are left out) is refused, naming the run's own value."""
    from limt_lerobot.online.config import TrainOnlineConfig
    from limt_lerobot.online.run_start import CONFIG_FILE, check_same_loop

    src, _ = one_epoch_run
    saved = src / CONFIG_FILE
    check_same_loop(TrainOnlineConfig(n_rollout=2, episode_steps=4, batch_size=2, seed=1000), saved)
    with pytest.raises(
        ValueError, match="was started with --episode_steps=4; this --resume asks for episode_steps=50"
    ):
        check_same_loop(TrainOnlineConfig(n_rollout=2, batch_size=2, seed=1000), saved)
