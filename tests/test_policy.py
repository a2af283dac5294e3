"""The LIMT policy in LeRobot: staged lerobot-train with resume, checkpoints, acting, errors, Hub push.

Uses a small play-table dataset recorded once per session (real PyBullet, scripted expert), tiny model
sizes and real MiniLM / LPIPS weights.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from factories import TINY, TINY_KW, run, tiny_config  # noqa: F401
from safetensors.torch import load_file

import lerobot_policy_limt  # noqa: F401  (registers the plugin)
from lerobot_policy_limt import LIMTPolicy
from lerobot_policy_limt.hub import HubUnreachableError, push_checkpoint
from limt_lerobot.evaluation.diagnostics import (
    action_by_instruction,
    collate,
    tokenizer_report,
    window_dataset,
)

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def trained(play_dataset, tmp_path_factory):
    """lerobot-train through all four stages (2 updates each), saving every 4 updates."""
    out = tmp_path_factory.mktemp("train") / "run"
    cmd = [
        str(BIN / "lerobot-train"),
        "--policy.type=limt",
        "--dataset.repo_id=local/play",
        f"--dataset.root={play_dataset}",
        "--policy.push_to_hub=false",
        "--steps=8",
        "--batch_size=4",
        "--num_workers=0",
        "--save_freq=4",
        "--log_freq=1",
        "--env_eval_freq=0",
        "--wandb.enable=false",
        "--policy.tokenizer_steps=2",
        "--policy.world_model_steps=2",
        "--policy.filtered_steps=2",
        f"--output_dir={out}",
        *TINY,
    ]
    p = run(cmd)
    return out, p.stdout + p.stderr


def test_lerobot_train_runs_every_stage(trained):
    out, log = trained
    for stage in range(4):
        assert f"stage:{stage}.000" in log, f"stage {stage} never ran"
    assert "wm_token_ce" in log and "relabeled_frac" in log and "ac_bc_nll" in log
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    names = {p.name for p in ckpt.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= names
    assert json.loads((ckpt / "config.json").read_text())["type"] == "limt"
    assert int(load_file(ckpt / "model.safetensors")["train_step"]) == 8
    # the perceptual network is a fixed metric, not part of the checkpoint
    assert not any(k.startswith("_lpips") for k in load_file(ckpt / "model.safetensors"))


def test_resume_continues_the_stage_counter(trained):
    out, _ = trained
    cfg = out / "checkpoints" / "000004" / "pretrained_model" / "train_config.json"
    assert int(load_file(cfg.parent / "model.safetensors")["train_step"]) == 4
    # resume from step 4 in a copy, to step 10: the counter (and so the stage) continues from 4
    import shutil

    copy = out.parent / "resumed"
    shutil.copytree(out, copy, symlinks=True)
    (copy / "checkpoints" / "last").unlink()
    (copy / "checkpoints" / "last").symlink_to("000004")
    shutil.rmtree(copy / "checkpoints" / "000008")
    rcfg = copy / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    data = json.loads(rcfg.read_text())
    data["output_dir"] = str(copy)
    rcfg.write_text(json.dumps(data))
    p = run([str(BIN / "lerobot-train"), f"--config_path={rcfg}", "--resume=true", "--steps=10"])
    log = p.stdout + p.stderr
    assert "stage:0.000" not in log and "stage:3.000" in log
    final = copy / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"
    assert int(load_file(final)["train_step"]) == 10


def test_from_pretrained_and_policy_path(trained, play_dataset):
    out, _ = trained
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = LIMTPolicy.from_pretrained(ckpt)
    assert policy.config.tokenizer.vocab_size == 32 and int(policy.train_step) == 8
    ds = window_dataset(play_dataset, policy.config.horizon)
    batch = collate(ds, [0, 5])
    obs = {
        "observation.images.static": batch["observation.images.static"][:, 0],
        "observation.state": batch["observation.state"][:, 0],
        "task": list(batch["task"]),
    }
    a = policy.select_action(obs)
    assert a.shape == (2, 7) and torch.isfinite(a).all() and set(a[:, -1].tolist()) <= {-1.0, 1.0}


def train_steps(policy: LIMTPolicy, ds, steps: int, batch: int = 8) -> list[dict]:
    """``steps`` lerobot-train-style updates (policy.forward + Adam) on random windows; returns the metrics."""
    opt = torch.optim.Adam(policy.get_optim_params())
    policy.train()
    rng = np.random.default_rng(0)
    out = []
    for _ in range(steps):
        loss, m = policy.forward(collate(ds, rng.choice(len(ds), batch, replace=False)))
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
        out.append(m)
    return out


def test_select_action_depends_on_the_instruction(play_dataset):
    """Behaviour cloning (the actor's BC term) on recorded play makes actions task dependent."""
    torch.manual_seed(0)
    cfg = tiny_config(
        tokenizer_steps=0, world_model_steps=0, filtered_steps=0, ac_lr=1e-3, ac_standardize_instructions=True
    )
    policy = LIMTPolicy(cfg)
    ds = window_dataset(play_dataset, cfg.horizon)
    before = action_by_instruction(policy, collate(ds, [0]))["mean_pairwise_max_abs_diff"]
    train_steps(policy, ds, 60)
    after = action_by_instruction(policy, collate(ds, [0]))
    # one state, six instructions: the untrained actor barely separates them, the trained one does
    assert after["mean_pairwise_max_abs_diff"] > max(10 * before, 1e-2), (before, after)


def test_tokenizer_learns_on_play_data(play_dataset):
    torch.manual_seed(0)
    cfg = tiny_config(
        tokenizer_steps=10_000,
        tokenizer_lr=2e-3,
        perceptual_weight=0.0,
        foreground_weight=3.0,
        tokenizer_channels=16,
        tokenizer_ch_mult=(1, 1, 2, 2, 4),
    )
    policy = LIMTPolicy(cfg)
    ds = window_dataset(play_dataset, 1)
    n_eps = ds.meta.total_episodes
    ep = np.asarray(ds.hf_dataset["episode_index"])
    train_idx, held_idx = np.nonzero(ep < n_eps - 2)[0], np.nonzero(ep >= n_eps - 2)[0]
    opt = torch.optim.Adam(policy.get_optim_params())
    rng = np.random.default_rng(0)
    held = collate(ds, rng.choice(held_idx, 24, replace=False))
    policy.tokenizer.set_background(held["observation.images.static"].flatten(0, 1))
    before = tokenizer_report(policy.eval(), held)
    policy.train()
    for _ in range(150):
        loss, _ = policy.forward(collate(ds, rng.choice(train_idx, 8, replace=False)))
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
    policy.eval()
    after = tokenizer_report(policy, held)
    # a tiny tokenizer in 150 CPU steps: reconstructions must improve several-fold on held-out frames,
    # also on the moving parts (the cpu config's bench measures the paper-style 1/3-of-mean-image target)
    assert after["image_l1"] < 0.5 * before["image_l1"], (before, after)
    assert after["foreground_image_l1"] < 0.7 * before["foreground_image_l1"], (before, after)
    assert after["image_codes_used"] >= 8, after  # of 32: dead-code re-initialisation keeps codes alive


def test_missing_features_are_named():
    cfg = tiny_config()
    cfg.input_features.pop("observation.images.static")
    with pytest.raises(ValueError, match="does not provide: an image"):
        LIMTPolicy(cfg)
    cfg = tiny_config(image_key="observation.images.wrist")  # a camera the features do not have
    with pytest.raises(ValueError, match="image_key='observation.images.wrist'.*observation.images.static"):
        LIMTPolicy(cfg)
    policy = LIMTPolicy(tiny_config())
    with pytest.raises(KeyError, match="task"):
        policy.forward(
            {
                "observation.images.static": torch.rand(1, 4, 3, 64, 64),
                "observation.state": torch.zeros(1, 4, 7),
                "action": torch.zeros(1, 4, 7),
                "next.reward": torch.zeros(1, 4),
            }
        )


def test_nan_loss_stops_training_with_a_message(play_dataset):
    policy = LIMTPolicy(tiny_config())
    batch = collate(window_dataset(play_dataset, 3), [0, 1])
    batch["observation.state"][0, 0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="tokenizer loss became nan"):
        policy.forward(batch)


def test_push_sends_checkpoint_processors_and_card(trained, monkeypatch):
    import huggingface_hub

    out, _ = trained
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    seen = {}

    class Repo:
        repo_id = "someone/limt-test"

    def create_repo(self, repo_id, **kw):
        seen["repo"] = repo_id
        return Repo()

    def upload_folder(self, repo_id, folder_path, allow_patterns=None, **kw):
        import fnmatch

        files = [
            p.name
            for p in Path(folder_path).iterdir()
            if any(fnmatch.fnmatch(p.name, pat) for pat in allow_patterns)
        ]
        seen["files"] = sorted(files)
        seen["card"] = (Path(folder_path) / "README.md").read_text()
        return None

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", create_repo)
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    push_checkpoint(ckpt, "someone/limt-test")
    assert seen["repo"] == "someone/limt-test"
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "README.md",
        "train_config.json",
    } <= set(seen["files"])
    assert "LIMT" in seen["card"] and "local/play" in seen["card"] and "library_name: lerobot" in seen["card"]


def test_push_without_network_is_a_clear_message(trained, monkeypatch):
    out, _ = trained
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setenv("HF_TOKEN", "hf_dummy")
    import huggingface_hub.constants as c

    monkeypatch.setattr(c, "ENDPOINT", "http://127.0.0.1:9")
    with pytest.raises(HubUnreachableError, match="cannot reach the Hub"):
        push_checkpoint(out / "checkpoints" / "last" / "pretrained_model", "someone/limt-test")


def test_planning_improves_on_the_actor_under_the_world_model(play_dataset):
    """CEM planning (plan_samples > 0): the chosen sequence scores at least the actor's own sequence under the
    world model (strictly better for some start), its score is reproducible, and select_action replans
    every plan_execute_steps actions."""
    torch.manual_seed(0)
    cfg = tiny_config(plan_samples=16, plan_elites=4, plan_iterations=2, plan_execute_steps=2)
    policy = LIMTPolicy(cfg).eval()
    ds = window_dataset(play_dataset, cfg.horizon)
    batch = collate(ds, [0, 5, 9])
    images, state = batch["observation.images.static"][:, 0], batch["observation.state"][:, 0]
    texts = ["open the drawer", "push the sliding door to the left", "turn on the led light"]
    proprio_n = policy.model.normalize_proprio(state.float())
    tokens = policy.tokenizer.encode(images.float(), proprio_n).tokens
    lang_ac = policy.model.embed_ac_instructions(texts)
    best, best_score, actor_score = policy.model.plan_sequence(tokens, proprio_n, texts, lang_ac)
    assert best.shape == (3, cfg.horizon, 7) and best.abs().max() <= 1
    assert (best_score >= actor_score).all() and (best_score > actor_score).any(), (best_score, actor_score)
    again = policy.model.plan_scores(
        tokens, proprio_n, policy.model.embed_instructions(texts), lang_ac, best[:, None]
    )[:, 0]
    torch.testing.assert_close(again, best_score, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="elites"):
        tiny_config(plan_samples=4, plan_elites=8)

    # acting: two planned actions are queued, so the policy plans on every second call
    calls = []
    orig = policy.model.plan
    policy.model.plan = lambda *a, **k: (calls.append(1), orig(*a, **k))[1]
    policy.reset()
    obs = {"observation.images.static": images[:1], "observation.state": state[:1], "task": texts[:1]}
    for _ in range(4):
        assert policy.select_action(obs).shape == (1, 7)
    assert len(calls) == 2


def test_scene_input_probe_learns_and_round_trips(play_dataset, tmp_path):
    """ac_scene_input: the probe decoding the articulated scene from tokens learns from the recorded scene
    state, the actor reads its estimate, and the checkpoint keeps it."""
    torch.manual_seed(0)
    cfg = tiny_config(
        tokenizer_steps=0, world_model_steps=0, filtered_steps=0, ac_scene_input=True, ac_lr=1e-3
    )
    ds = window_dataset(play_dataset, cfg.horizon)
    policy = LIMTPolicy(cfg, dataset_stats=ds.meta.stats)
    assert policy.actor_critic.config.proprio_dim == 13
    mses = [m["scene_probe_mse"] for m in train_steps(policy, ds, 120)]
    assert np.mean(mses[-10:]) < 0.75 * np.mean(mses[:5]), mses  # (an untrained tokenizer's codes)
    batch = collate(ds, [0])
    obs = {
        "observation.images.static": batch["observation.images.static"][:, 0],
        "observation.state": batch["observation.state"][:, 0],
        "task": ["open the drawer"],
    }
    policy.eval().reset()
    a = policy.select_action(obs)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = LIMTPolicy.from_pretrained(tmp_path / "ckpt").eval()
    torch.testing.assert_close(loaded.select_action(obs), a)
    torch.testing.assert_close(loaded.model.scene_std, policy.model.scene_std)
    # the probe needs the recorded scene state in the batch
    del batch["observation.scene_state"]
    policy.train()
    with pytest.raises(KeyError, match="scene_state"):
        policy.forward(batch)


@pytest.mark.parametrize("snap_by, need", [("mean_cosine", 5), ("classifier", 6)])
def test_instruction_snap_maps_to_training_paraphrases(snap_by, need):
    """instruction_snap: training paraphrases map to themselves; held-out instructions map to some training
    paraphrase, of the right task for at least 5 of the 6 target tasks by mean cosine (measured: all but
    close_drawer) and for all 6 with the classifier."""
    from limt_lerobot.tasks.registry import PLAY_TASKS, TARGET_TASKS, get_task, task_of_instruction

    policy = LIMTPolicy(tiny_config(instruction_snap=True, instruction_snap_by=snap_by))
    plain = LIMTPolicy(tiny_config())
    train = [t for name in PLAY_TASKS for t in get_task(name).train_instructions]
    with torch.inference_mode():  # as in evaluation (the snap's classifier is fitted on first use)
        first = policy.model.embed_instructions(train[:12])
    torch.testing.assert_close(first, plain.model.embed_instructions(train[:12]))
    bank = plain.model.embed_instructions(train)
    right = 0
    for name in TARGET_TASKS:
        task = get_task(name)
        held = list(getattr(task, "val_instructions", None) or [task.val_instruction])
        snapped = policy.model.embed_instructions(held)
        idx = [int(((bank - e) ** 2).sum(-1).argmin()) for e in snapped]
        assert all(float(((bank[i] - e) ** 2).sum()) < 1e-8 for i, e in zip(idx, snapped))
        right += all(task_of_instruction(train[i]) == name for i in idx)
    assert right >= need, right


def test_ac_instruction_prototype_one_vector_per_task():
    """ac_instruction_prototype: every training paraphrase of a task, and its held-out instruction (through the
    classifier), give the actor-critic the same vector, the mean of the task's paraphrase embeddings; tasks
    get different vectors; the world model's embedding is untouched; off, the actor-critic reads MiniLM."""
    from limt_lerobot.tasks.registry import TARGET_TASKS, get_task

    policy = LIMTPolicy(tiny_config(ac_instruction_prototype=True, instruction_snap_by="classifier"))
    plain = LIMTPolicy(tiny_config())
    protos = []
    for name in TARGET_TASKS:
        task = get_task(name)
        texts = list(task.train_instructions) + [task.val_instruction]
        with torch.inference_mode():
            ac = policy.model.embed_ac_instructions(texts)
        raw = plain.model.embed_instructions(list(task.train_instructions))
        torch.testing.assert_close(ac, raw.mean(0, keepdim=True).expand_as(ac), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(
            policy.model.embed_instructions(texts), plain.model.embed_instructions(texts)
        )
        protos.append(ac[0])
    assert torch.cdist(torch.stack(protos), torch.stack(protos)).add(torch.eye(len(protos))).min() > 1e-3
    texts = list(get_task("open_drawer").train_instructions[:3])
    torch.testing.assert_close(
        plain.model.embed_ac_instructions(texts), plain.model.embed_instructions(texts)
    )


def test_world_model_report_ranks_per_task_over_the_same_windows(play_dataset):
    """The diagnostics' expert-versus-random ranking, split per task: the per-task windows add up to the ranked
    windows and their window-weighted ranking is the pooled one (the breakdown the bench reads per task)."""
    from limt_lerobot.evaluation.diagnostics import world_model_report

    torch.manual_seed(0)
    cfg = tiny_config()
    policy = LIMTPolicy(cfg).eval()
    ds = window_dataset(play_dataset, cfg.horizon)
    batch = collate(ds, list(range(0, min(len(ds), 40), 2)))
    with torch.no_grad():
        rep = world_model_report(policy, batch, seed=0)
    for scores in (rep, rep["as_recorded"], *rep["by_group"].values()):
        if "ranked_windows" not in scores:
            continue
        per_task = scores["ranking_by_task"]
        assert sum(v["windows"] for v in per_task.values()) == scores["ranked_windows"] > 0
        pooled = sum(v["windows"] * v["expert_ranked_above_random"] for v in per_task.values())
        assert pooled / scores["ranked_windows"] == pytest.approx(scores["expert_ranked_above_random"])
        assert all(0.0 <= v["expert_ranked_above_random"] <= 1.0 for v in per_task.values())
    assert "ranked_windows" in rep, "no window was long enough to rank"


def test_the_bc_control_learns_by_cloning_alone(play_dataset, monkeypatch):
    """``actor_critic.imagination=false`` (issue 37's BC control): the actor-critic stage never imagines and
    never trains the critic or the world model; its BC loss falls on the play data, and the config refuses it
    without a BC term."""
    from limt_lerobot.models.actor_critic import ActorCriticConfig

    torch.manual_seed(0)
    cfg = tiny_config(tokenizer_steps=0, world_model_steps=0, filtered_steps=0, ac_lr=1e-3)
    cfg.actor_critic.imagination = False
    policy = LIMTPolicy(cfg)
    assert policy.stage == "actor_critic"
    monkeypatch.setattr(policy.model, "imagine", lambda *a, **k: pytest.fail("the BC control imagined"))
    wm_before = {k: v.clone() for k, v in policy.world_model.state_dict().items()}
    critic_before = [p.clone() for n, p in policy.actor_critic.named_parameters() if "critic" in n]
    ds = window_dataset(play_dataset, cfg.horizon)
    nll = [m["ac_bc_nll"] for m in train_steps(policy, ds, 60)]
    assert np.mean(nll[-10:]) < 0.8 * np.mean(nll[:5]), nll
    for k, v in policy.world_model.state_dict().items():
        assert torch.equal(v, wm_before[k]), k
    after = [p for n, p in policy.actor_critic.named_parameters() if "critic" in n]
    assert critic_before and all(torch.equal(a, b) for a, b in zip(after, critic_before))
    with pytest.raises(ValueError, match="bc_weight > 0"):
        ActorCriticConfig(imagination=False, bc_weight=0.0)
