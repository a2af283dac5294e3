"""Hub helpers for LIMT checkpoints: the model card and clear errors when the Hub cannot be reached."""

from __future__ import annotations

import contextlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from huggingface_hub import HfApi, ModelCard, ModelCardData

# What a LeRobot checkpoint directory holds that belongs on the Hub.
CHECKPOINT_PATTERNS = ["*.safetensors", "*.json", "*.md"]


class HubUnreachableError(SystemExit):
    """Raised (as a clean exit with a message, no traceback) when a push cannot reach the Hub."""


@contextlib.contextmanager
def hub_errors_as_messages(repo_id: str | None):
    """Turn network / auth failures of a Hub call into one clear message."""
    import requests
    from huggingface_hub.errors import HfHubHTTPError, LocalTokenNotFoundError

    try:
        yield
    except (requests.exceptions.ConnectionError, requests.exceptions.Timeout, ConnectionError, OSError) as e:
        raise HubUnreachableError(
            f"push to the Hugging Face Hub failed: cannot reach the Hub for repo {repo_id!r} ({type(e).__name__}). "
            "Check the network (or HF_ENDPOINT), then push the saved checkpoint again with "
            "`python -m lerobot_policy_limt.hub --checkpoint_dir=DIR --repo_id=ID`."
        ) from None
    except LocalTokenNotFoundError:
        raise HubUnreachableError(
            f"push to {repo_id!r} failed: not logged in; run `hf auth login` first"
        ) from None
    except HfHubHTTPError as e:
        raise HubUnreachableError(f"push to {repo_id!r} failed: the Hub answered {e}") from None


def make_model_card(
    config, dataset_repo_id, license=None, tags=None, cfg=None, dataset_meta=None
) -> ModelCard:
    """A model card that says what the checkpoint is: LIMT, its stage, config and dataset."""
    data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | {"robotics", "lerobot", "limt", "world-model", "model-based-rl"}),
        model_name="limt",
        datasets=dataset_repo_id,
    )
    a, b, c = config.stage_boundaries
    lines = [
        "---",
        data.to_yaml(),
        "---",
        "",
        "# LIMT policy (language-informed multi-task visual world model)",
        "",
        "A LeRobot policy (`--policy.type=limt`, plugin `lerobot_policy_limt`) implementing LIMT: a VQ tokenizer over",
        "the 64x64 static camera image and the 7-d proprioception, frozen all-MiniLM-L6-v2 instruction embeddings, a",
        "GPT-style world model conditioned on the instruction, and an actor-critic trained in imagination.",
        "",
        f"- Training dataset: `{dataset_repo_id}`"
        + (
            f" ({dataset_meta.total_episodes} episodes, {dataset_meta.total_frames} frames)"
            if dataset_meta is not None
            else ""
        ),
        f"- Stages: tokenizer until update {a}, world model (with relabeling) until {b}, filtered until {c}, then actor-critic.",
        f"- Target tasks: {', '.join(config.target_tasks)}",
        f"- Instruction encoder: world model `{config.language.encoder}`, actor-critic `{config.language.actor_critic_encoder}`",
        f"- Sizes: tokenizer N={config.tokenizer.vocab_size}, d_enc={config.tokenizer.embed_dim}; world model D={config.world_model.embed_dim}, "
        f"L={config.world_model.num_layers}, H={config.horizon}; actor-critic {config.actor_critic.hidden_layers}x{config.actor_critic.hidden_dim}",
    ]
    if cfg is not None:
        lines.append(
            f"- Trained for {getattr(cfg, 'steps', '?')} updates, batch size {getattr(cfg, 'batch_size', '?')}"
        )
    lines += [
        "",
        "## Use",
        "",
        "```python",
        "import lerobot_policy_limt  # registers the plugin",
        "from lerobot_policy_limt import LIMTPolicy",
        'policy = LIMTPolicy.from_pretrained("<this repo or path>")',
        "```",
        "",
        "```bash",
        "lerobot-eval --policy.path=<this repo or path> --env.type=limt_playtable --eval.n_episodes=20",
        "```",
        "",
        "## Config",
        "",
        "```json",
        json.dumps(_config_summary(config), indent=1),
        "```",
        "",
    ]
    return ModelCard("\n".join(lines))


def _config_summary(config) -> dict:
    keys = [
        "tokenizer.vocab_size",
        "tokenizer.embed_dim",
        "tokenizer.channels",
        "horizon",
        "world_model.embed_dim",
        "world_model.num_layers",
        "world_model.num_heads",
        "world_model.reward_loss_weight",
        "world_model.proprio_head_weight",
        "actor_critic.hidden_layers",
        "actor_critic.hidden_dim",
        "actor_critic.gamma",
        "actor_critic.lam",
        "actor_critic.entropy_weight",
        "actor_critic.bc_weight",
        "actor_critic.return_normalization",
        "language.encoder",
        "language.actor_critic_encoder",
        "tokenizer_steps",
        "world_model_steps",
        "filtered_steps",
    ]
    out = {}
    for k in keys:
        part, _, leaf = k.rpartition(".")
        # a part's whole spec (options, shapes and fixed internals) where the config builds one
        v = getattr(config, f"{part}_config", None) or getattr(config, part) if part else config
        out[k] = getattr(v, leaf)
    return out


def push_checkpoint(
    checkpoint_dir: str | Path, repo_id: str, private: bool | None = None, dataset_repo_id: str | None = None
) -> str:
    """Push a saved LIMT checkpoint directory (``.../pretrained_model``: weights, config, processors) with its card."""
    from .configuration_limt import LIMTConfig

    path = Path(checkpoint_dir)
    if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
        raise FileNotFoundError(
            f"{path} is not a LeRobot checkpoint (needs config.json and model.safetensors)"
        )
    config = LIMTConfig.from_pretrained(path)
    if dataset_repo_id is None and (path / "train_config.json").is_file():
        dataset_repo_id = (
            json.loads((path / "train_config.json").read_text()).get("dataset", {}).get("repo_id")
        )
    card = make_model_card(config, dataset_repo_id or "unknown")
    with hub_errors_as_messages(repo_id):
        api = HfApi()
        repo = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
        card.save(str(path / "README.md"))
        info = api.upload_folder(
            repo_id=repo,
            repo_type="model",
            folder_path=str(path),
            commit_message="Upload LIMT checkpoint",
            allow_patterns=CHECKPOINT_PATTERNS,
        )
    return str(getattr(info, "repo_url", repo))


@dataclass
class PushCheckpointConfig:
    """Push a LIMT checkpoint directory (``.../pretrained_model``) to the Hugging Face Hub."""

    checkpoint_dir: str | None = None
    # user/name
    repo_id: str | None = None
    private: bool = False


def main(argv=None) -> int:
    import draccus

    cfg = draccus.parse(PushCheckpointConfig, args=argv, prog="python -m lerobot_policy_limt.hub")
    if not cfg.checkpoint_dir or not cfg.repo_id:
        print("push needs --checkpoint_dir=DIR and --repo_id=USER/NAME", file=sys.stderr)
        return 2
    print(push_checkpoint(cfg.checkpoint_dir, cfg.repo_id, private=cfg.private or None))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
