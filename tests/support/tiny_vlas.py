"""π0, π0.5 and SmolVLA at toy size, with random weights and an offline tokenizer.

LeRobot's ``PI0Config`` cannot make π0 small: the Gemma variants are fixed (2 B + 300 M)
and the SigLIP tower is hard-coded to 27 layers.  This module builds the very same LeRobot
classes (``PaliGemmaWithExpertModel``, ``PI0Pytorch``/``PI05Pytorch``, ``PI0Policy``/
``PI05Policy``) from small Hugging Face configs instead, and their pre/post-processors
with the same steps as LeRobot's factories, the gated PaliGemma tokenizer replaced by a
word-level tokenizer built on the spot.  It is test support, not part of the package: the
tests and ``benchmarks/bench_base_decode.py`` decode with it on a CPU, and every code path
of the adapters is the one a real checkpoint takes.

SmolVLA needs no such surgery: its config names the VLM by a path, so
:func:`shrunken_smolvla` writes a toy SmolVLM folder (config, tokenizer, processor) and
LeRobot's own constructors and processor factory build everything from it, offline; such a
policy even saves and reloads like a real one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi0 import modeling_pi0
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.policies.pi_gemma import PaliGemmaForConditionalGenerationWithPiGemma, PiGemmaForCausalLM
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import (
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE
from torch import nn
from transformers import PreTrainedTokenizerFast
from transformers.models.auto import CONFIG_MAPPING

VOCAB_WORDS = (
    "press the button plug insert peg into hole socket usb port left right arm pick place push "
    "a an and of on to with task state action : ."
).split()


@dataclass
class ShrunkenSize:
    """Widths and depths of the toy model (π0's real ones: 2048 × 18 VLM, 1024 × 18 expert,
    SigLIP 1152 × 27 at 224²)."""

    vlm_width: int = 64
    expert_width: int = 32
    depth: int = 2
    #: LeRobot's joint prefix+suffix attention (the training forward) assumes 8 heads.
    heads: int = 8
    head_dim: int = 8
    vision_width: int = 32
    vision_depth: int = 1
    vision_heads: int = 2
    image_size: int = 32
    patch_size: int = 8


def offline_tokenizer() -> PreTrainedTokenizerFast:
    """A word-level tokenizer over task words and the numbers 0..255 (π0.5 writes the
    discretized state into its prompt)."""
    from tokenizers import Tokenizer, models, pre_tokenizers

    words = ["<pad>", "<unk>", "<bos>", *VOCAB_WORDS, *map(str, range(256))]
    tokenizer = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace(), pre_tokenizers.Punctuation()])
    return PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>")


def _paligemma_with_expert(module, size: ShrunkenSize, vocab_size: int, expert_adarms: bool):
    vlm = CONFIG_MAPPING["paligemma"]()
    vlm._vocab_size = vocab_size  # noqa: SLF001
    vlm.image_token_index = vocab_size - 1
    text = vlm.text_config
    text.hidden_size, text.intermediate_size = size.vlm_width, 4 * size.vlm_width
    text.num_attention_heads, text.num_key_value_heads, text.head_dim = size.heads, 1, size.head_dim
    text.num_hidden_layers, text.vocab_size = size.depth, vocab_size
    text.hidden_activation, text.use_adarms, text.adarms_cond_dim = "gelu_pytorch_tanh", False, None
    vision = vlm.vision_config
    vision.image_size, vision.patch_size = size.image_size, size.patch_size
    vision.hidden_size, vision.intermediate_size = size.vision_width, 4 * size.vision_width
    vision.num_hidden_layers, vision.num_attention_heads = size.vision_depth, size.vision_heads
    vision.projection_dim, vision.projector_hidden_act = size.vlm_width, "gelu_fast"
    vlm.text_config.dtype = vlm.vision_config.dtype = "float32"
    expert = CONFIG_MAPPING["gemma"](
        head_dim=size.head_dim, hidden_size=size.expert_width, intermediate_size=4 * size.expert_width,
        num_attention_heads=size.heads, num_hidden_layers=size.depth, num_key_value_heads=1,
        vocab_size=vocab_size, hidden_activation="gelu_pytorch_tanh", dtype="float32",
        use_adarms=expert_adarms, adarms_cond_dim=size.expert_width if expert_adarms else None,
    )
    model = module.PaliGemmaWithExpertModel.__new__(module.PaliGemmaWithExpertModel)
    nn.Module.__init__(model)
    model.freeze_vision_encoder = model.train_expert_only = False
    model.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm)
    model.gemma_expert = PiGemmaForCausalLM(config=expert)
    model.gemma_expert.model.embed_tokens = None
    return model.to(torch.float32)


def _features(config, cameras: list[str], action_dim: int, size: ShrunkenSize) -> None:
    config.input_features = {
        f"{OBS_IMAGES}.{camera}": PolicyFeature(FeatureType.VISUAL, (3, size.image_size, size.image_size))
        for camera in cameras
    }
    config.input_features[OBS_STATE] = PolicyFeature(FeatureType.STATE, (action_dim,))
    config.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))}


def shrunken_pi0(variant: str = "pi0", cameras=("left_wrist", "right_wrist", "top"), action_dim: int = 14,
                 chunk_size: int = 30, n_action_steps: int = 10, size: ShrunkenSize | None = None, seed: int = 0):
    """A toy ``PI0Policy`` (``variant="pi0"``) or ``PI05Policy`` (``"pi05"``) with random
    weights, and its pre/post-processors (identity normalization: no dataset statistics)."""
    size = size or ShrunkenSize()
    torch.manual_seed(seed)
    tokenizer = offline_tokenizer()
    common = dict(chunk_size=chunk_size, n_action_steps=n_action_steps, device="cpu", push_to_hub=False,
                  image_resolution=(size.image_size, size.image_size), tokenizer_max_length=16)
    if variant == "pi0":
        config, module, policy_cls = PI0Config(**common), modeling_pi0, modeling_pi0.PI0Policy
    elif variant == "pi05":
        config, module, policy_cls = PI05Config(**common), modeling_pi05, modeling_pi05.PI05Policy
    else:
        raise ValueError(f"variant must be 'pi0' or 'pi05', got {variant!r}.")
    _features(config, list(cameras), action_dim, size)

    core_cls = module.PI0Pytorch if variant == "pi0" else module.PI05Pytorch
    core = core_cls.__new__(core_cls)
    nn.Module.__init__(core)
    core.config, core.rtc_processor, core.gradient_checkpointing_enabled = config, None, False
    core.paligemma_with_expert = _paligemma_with_expert(module, size, len(tokenizer), variant == "pi05")
    width = size.expert_width
    core.action_in_proj = nn.Linear(config.max_action_dim, width)
    core.action_out_proj = nn.Linear(width, config.max_action_dim)
    if variant == "pi0":
        core.state_proj = nn.Linear(config.max_state_dim, width)
        core.action_time_mlp_in, core.action_time_mlp_out = nn.Linear(2 * width, width), nn.Linear(width, width)
    else:
        core.time_mlp_in, core.time_mlp_out = nn.Linear(width, width), nn.Linear(width, width)

    policy = policy_cls.__new__(policy_cls)
    PreTrainedPolicy.__init__(policy, config)
    policy.init_rtc_processor()
    policy.model = core
    policy.reset()

    steps = make_default_policy_processor_steps(config, None)
    tokenize = TokenizerProcessorStep(tokenizer=tokenizer, max_length=config.tokenizer_max_length,
                                      padding_side="right", padding="max_length")
    if variant == "pi0":
        inputs = [steps.rename_observations, steps.add_batch_dim, Pi0NewLineProcessor(), tokenize,
                  steps.to_device, steps.normalize]
    else:
        inputs = [steps.rename_observations, steps.add_batch_dim, steps.normalize,
                  Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.max_state_dim), tokenize,
                  steps.to_device]
    preprocessor, postprocessor = make_policy_processor_pipelines(
        input_steps=inputs, output_steps=[steps.unnormalize, steps.to_cpu]
    )
    return policy.eval(), preprocessor, postprocessor


SMOLVLM_SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def write_tiny_smolvlm(folder: str | Path, size: ShrunkenSize | None = None) -> Path:
    """A SmolVLM at toy size (config, word-level tokenizer with SmolVLM's special tokens,
    processor) in ``folder``, loadable by ``from_pretrained`` without a network."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import SmolVLMConfig, SmolVLMProcessor
    from transformers.models.smolvlm.image_processing_smolvlm import SmolVLMImageProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    size, folder = size or ShrunkenSize(), Path(folder)
    words = ["<pad>", "<unk>", *SMOLVLM_SPECIAL_TOKENS.values(), *VOCAB_WORDS]
    backend = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, pad_token="<pad>", unk_token="<unk>",
                                        extra_special_tokens=SMOLVLM_SPECIAL_TOKENS)
    config = SmolVLMConfig(
        text_config=dict(model_type="llama", hidden_size=size.vlm_width, intermediate_size=2 * size.vlm_width,
                         num_hidden_layers=size.depth, num_attention_heads=size.heads, num_key_value_heads=1,
                         head_dim=size.vlm_width // size.heads, vocab_size=len(tokenizer)),
        vision_config=dict(hidden_size=size.vision_width, intermediate_size=2 * size.vision_width,
                           num_hidden_layers=size.vision_depth, num_attention_heads=size.vision_heads,
                           image_size=size.image_size, patch_size=size.patch_size),
        scale_factor=2, image_token_id=tokenizer.image_token_id,
    )
    config.save_pretrained(folder)
    SmolVLMProcessor(image_processor=SmolVLMImageProcessor(), video_processor=SmolVLMVideoProcessor(),
                     tokenizer=tokenizer, image_seq_len=4).save_pretrained(folder)
    return folder


def shrunken_smolvla(folder: str | Path, cameras=("left_wrist", "right_wrist", "top"), action_dim: int = 14,
                     chunk_size: int = 30, n_action_steps: int = 10, size: ShrunkenSize | None = None,
                     seed: int = 0):
    """A toy ``SmolVLAPolicy`` over a tiny SmolVLM written to ``folder``, with LeRobot's
    own processors (identity normalization: no dataset statistics)."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    size = size or ShrunkenSize()
    vlm = write_tiny_smolvlm(folder, size)
    torch.manual_seed(seed)
    config = SmolVLAConfig(vlm_model_name=str(vlm), load_vlm_weights=False, num_vlm_layers=size.depth,
                           chunk_size=chunk_size, n_action_steps=n_action_steps,
                           resize_imgs_with_padding=(size.image_size, size.image_size), device="cpu",
                           push_to_hub=False, tokenizer_max_length=16)
    _features(config, list(cameras), action_dim, size)
    policy = SmolVLAPolicy(config)
    preprocessor, postprocessor = make_smolvla_pre_post_processors(config)
    return policy.eval(), preprocessor, postprocessor
