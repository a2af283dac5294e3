"""The paper's baselines as LeRobot policies (registered by the ``lerobot_policy_limt`` plugin's import).

* ``--policy.type=mtsac``: multi-task SAC on raw 64x64 images (``encoder=raw``, MT-SAC:raw) or on a frozen
  pretrained LIMT tokenizer's token embeddings (``encoder=token``, MT-SAC:token);
* ``--policy.type=mbrl_st``: MBRL-ST, one LIMT per target task, no sharing (every sample trains only the
  model of its task);
* ``--policy.type=lcbc``: LC-BC, language-conditioned behaviour cloning on the offline play data.

LIMT:nl and LIMT:nlac are configs of LIMT itself (``instruction_encoder`` / ``actor_critic_instruction``).
All of them train with ``lerobot-train`` (``forward`` returns the loss, ``update`` runs after each step)
and online with ``limt train-online``; ``limt experiment`` compares them under one budget.

The modules follow LeRobot's file conventions (``configuration_X`` / ``modeling_X`` / ``processor_X``).
"""
