"""LIMT models: tokenizer, perceptual loss, world model, actor-critic, MT-SAC."""
