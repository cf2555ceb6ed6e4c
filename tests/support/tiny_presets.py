"""lerobot-train presets of a tiny Imagine-RL critic and a tiny VTLWM, for the tests that run
the online loop and the reproduction end to end."""

RL_PRESET = {
    "policy": {"type": "imagine_rl", "device": "cpu", "push_to_hub": False, "image_size": 32, "num_critics": 2,
               "feature_dim": 32, "attention_width": 32, "attention_heads": 2, "attention_head_dim": 16,
               "head_hidden": 32},
    "dataset": {"repo_id": "local/buffer_transitions"},
    "batch_size": 4, "steps": 2, "num_workers": 0, "log_freq": 1, "save_freq": 1000000, "wandb": {"enable": False},
}
WM_PRESET = {
    "policy": {"type": "vtlwm", "device": "cpu", "push_to_hub": False, "image_size": 32, "patch_size": 16,
               "embed_dim": 32, "encoder_depth": 1, "encoder_heads": 2, "predictor_dim": 32, "predictor_depth": 1,
               "predictor_heads": 2, "action_embed_dim": 16, "sigreg_projections": 16},
    "dataset": {"repo_id": "local/buffer_frames"},
    "batch_size": 4, "steps": 2, "num_workers": 0, "log_freq": 1, "save_freq": 1000000, "wandb": {"enable": False},
}
