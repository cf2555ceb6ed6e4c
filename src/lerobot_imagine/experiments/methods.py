"""The methods the experiments compare, by the ids their phases and tables use."""

from __future__ import annotations

#: The two imitation baselines (each a ``train-base`` preset).
BASES = ("flow_base", "ta_vla")
#: The two noise-space RL methods over the frozen base.
RL_METHODS = ("dsrl", "imagine_rl")
#: Imagine-RL with one part of its critic removed: the ``lerobot-imagine train`` fields that
#: remove it.  A run of ablation ``a`` has the method id ``imagine_rl-<a>``.
ABLATIONS = {
    "no_confidence": {"label": "no residual confidence (α ≡ 1)", "fields": {"confidence_guidance": False}},
    "no_torque": {"label": "no torque branch", "fields": {"world_model_modalities": ["z"]}},
    "history_only": {"label": "no future tokens (history only)", "fields": {"world_model_tokens": "history"}},
    "future_only": {"label": "no history tokens (future only)", "fields": {"world_model_tokens": "future"}},
}
LABELS = {"flow_base": "base (flow_base)", "ta_vla": "TA-VLA-style base", "dsrl": "DSRL", "imagine_rl": "Imagine-RL",
          **{f"imagine_rl-{name}": f"Imagine-RL, {a['label']}" for name, a in ABLATIONS.items()}}
