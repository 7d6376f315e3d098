"""The vision-language backbone: a Hugging Face Qwen VL model, its tokenizer and processor, LoRA.

    bb = build_backbone(VLMConfig(), num_codes=K)     # tiny random Qwen3.5-VL + spatial vocab + LoRA
    out = bb(input_ids, attention_mask, pixel_values=pv, image_grid_thw=thw)
        out.hidden_states  (B, T, D)  last decoder layer, after the final norm
        out.logits         (B, T, V)  LM head (None with compute_logits=False; see lm_logits)
    bb.save_pretrained(d);  bb2 = Backbone.from_pretrained(d)

Families (one wrapper, a table of transformers classes):

    family       config class       model class                          image processor
    qwen3_5      Qwen3_5Config      Qwen3_5ForConditionalGeneration      Qwen2VLImageProcessorPil
    qwen3_vl     Qwen3VLConfig      Qwen3VLForConditionalGeneration      Qwen2VLImageProcessorPil
    qwen2_5_vl   Qwen2_5_VLConfig   Qwen2_5_VLForConditionalGeneration   Qwen2VLImageProcessorPil

All three share the module layout transformers 5 gives them: model.visual.{patch_embed, blocks,
merger} (+ deepstack_merger_list for Qwen3-VL), model.language_model.{embed_tokens, layers,
norm}, lm_head; LoRA targets and full-trained parts are chosen by those names.

Weights: `pretrained_path` loads a local checkpoint with `from_pretrained(local_files_only=True)`;
None builds the tiny random model of `VLMConfig.tiny` with the locally built tokenizer. Random
initialisations (tiny weights, LoRA A) are seeded by `VLMConfig.seed`: one config, one backbone.

Training setup (`VLMConfig` picks it): everything frozen, then one peft LoRA adapter carrying
  - LoRA on the LM decoder layers and/or the ViT blocks and/or the projector (merger);
  - `modules_to_save` copies of the fully trained parts (projector, optionally the ViT);
  - `trainable_token_indices` = the ids `add_spatial_tokens` added, on `embed_tokens` and
    `lm_head`: peft trains a (n_new, D) delta for just those rows and swaps them into the
    frozen matrix in the forward pass, so the vocabulary matrix (248k x 2048 = 0.5 B
    parameters at 2B scale) stays frozen. With tied embeddings (Qwen3.5-2B) peft ties the LM
    head's rows to the same delta; untied, the head gets its own.
Only the adapter is saved for a real checkpoint; a tiny model's random base is saved beside it.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from ..fileio import check_library_dir, read_json
from ..pretrained import PreTrained
from .configuration import VLMConfig
from .positions import grid_position_ids
from .processor import VLMProcessor, load_processor, tiny_image_processor
from .tiny_tokenizer import (
    IMAGE_PAD,
    VIDEO_PAD,
    VISION_END,
    VISION_START,
    build_tiny_tokenizer,
)
from .vocab import BEV_OPEN, WORLD_OPEN, SpatialVocab, add_spatial_tokens, init_new_rows

# what a saved backbone's processor/ must hold for AutoTokenizer (a fast tokenizer: Qwen's and the tiny one)
TOKENIZER_FILES = ("tokenizer_config.json", "tokenizer.json")

LM_LAYERS = "model.language_model.layers."
VISION_BLOCKS = "model.visual.blocks."
VISUAL = "model.visual"
PROJECTOR_NAMES = ("merger", "deepstack_merger_list")  # children of model.visual that map vision -> LM
LEGACY_FORMAT = 1  # backbone.json's format before pretrained.py's


@dataclass(frozen=True)
class FamilySpec:
    """transformers class names of one model family."""

    config_class: str
    model_class: str
    image_processor_class: str
    model_type: str  # config.json "model_type" of its checkpoints


FAMILIES: dict[str, FamilySpec] = {
    "qwen3_5": FamilySpec("Qwen3_5Config", "Qwen3_5ForConditionalGeneration", "Qwen2VLImageProcessorPil", "qwen3_5"),
    "qwen3_vl": FamilySpec("Qwen3VLConfig", "Qwen3VLForConditionalGeneration", "Qwen2VLImageProcessorPil", "qwen3_vl"),
    "qwen2_5_vl": FamilySpec("Qwen2_5_VLConfig", "Qwen2_5_VLForConditionalGeneration", "Qwen2VLImageProcessorPil",
                             "qwen2_5_vl"),
}


def family_classes(family: str):
    """(config class, model class) of a family."""
    import transformers

    spec = FAMILIES[family]
    return getattr(transformers, spec.config_class), getattr(transformers, spec.model_class)


def _torch_dtype(name: str) -> torch.dtype:
    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[name]


@dataclass
class BackboneOutput:
    """hidden_states (B, T, D) after the final norm; logits (B, T', V) or None; cache for decoding."""

    hidden_states: torch.Tensor
    logits: torch.Tensor | None
    cache: object | None = None


class Backbone(PreTrained, nn.Module):
    """A (peft-wrapped) Qwen VL model with its tokenizer, processor and spatial vocabulary.

    model: the transformers model, or the PeftModel around it when anything trains.
    hf_model: the transformers ...ForConditionalGeneration inside (LoRA layers injected in place).
    tokenizer / processor: see processor.py. vocab: the SpatialVocab, or None.
    hidden_size: D of the LM.
    spatial_grid: (H', W') when the `<bev_*>` spans take the M-RoPE grid layout of
        positions.py (set by TPSDriveModel from PromptConfig.bev_positions = "grid"); None
        keeps transformers' text positions. `rope_index` and `forward` apply it.
    """

    def __init__(self, cfg: VLMConfig, model: nn.Module, tokenizer, processor: VLMProcessor,
                 vocab: SpatialVocab | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = model
        self.tokenizer = tokenizer
        self.processor = processor
        self.vocab = vocab
        self.spatial_grid: tuple[int, int] | None = None

    # -- structure ----------------------------------------------------------------------------

    @property
    def is_peft(self) -> bool:
        from peft import PeftModel

        return isinstance(self.model, PeftModel)

    @property
    def hf_model(self) -> nn.Module:
        return self.model.get_base_model() if self.is_peft else self.model

    @property
    def hf_config(self):
        return self.hf_model.config

    @property
    def hidden_size(self) -> int:
        return int(self.hf_config.get_text_config().hidden_size)

    @property
    def num_embeddings(self) -> int:
        """Rows of the input embedding (>= len(tokenizer); checkpoints pad it)."""
        return int(self.hf_model.get_input_embeddings().weight.shape[0])

    # -- forward ------------------------------------------------------------------------------

    def get_input_embeddings(self) -> nn.Module:
        """The input embedding module (peft's TrainableTokensWrapper when new rows train)."""
        return self.hf_model.get_input_embeddings()

    def embed(self, input_ids: torch.Tensor) -> torch.Tensor:
        """(B, T) ids -> (B, T, D) input embeddings (text rows; image tokens get their pad row)."""
        return self.get_input_embeddings()(input_ids)

    def lm_logits(self, hidden_states: torch.Tensor) -> torch.Tensor:
        """(..., D) hidden states -> (..., V) logits of the LM head (new rows swapped in)."""
        return self.hf_model.lm_head(hidden_states)

    def forward(self, input_ids: torch.Tensor | None = None, attention_mask: torch.Tensor | None = None,
                pixel_values: torch.Tensor | None = None, image_grid_thw: torch.Tensor | None = None,
                mm_token_type_ids: torch.Tensor | None = None, inputs_embeds: torch.Tensor | None = None,
                position_ids: torch.Tensor | None = None, cache=None, use_cache: bool = False,
                compute_logits: bool = True, logits_to_keep: int = 0,
                input_offsets: torch.Tensor | None = None) -> BackboneOutput:
        """One pass of the LM (and of the ViT when pixel_values are given).

        input_ids (B, T) | inputs_embeds (B, T, D); attention_mask (B, T) 1 = token;
        pixel_values (P, C*tp*p*p) and image_grid_thw (N, 3) from the processor, one
        `<|image_pad|>` per image token in input_ids; mm_token_type_ids (B, T) (derived from
        input_ids when omitted); position_ids: M-RoPE positions (3, B, T) (derived when omitted);
        cache / use_cache: transformers' cache for incremental decoding.
        logits_to_keep: 0 = logits at every position, k = the last k only.
        input_offsets (B, T, D): added to the input embeddings of input_ids (residual_inputs.py: B_t's
        residual codes at the current map; 0 elsewhere); input_ids still give the positions and the
        image placeholders.
        """
        inner = self.hf_model.model
        if cache is None:
            inner.rope_deltas = None  # transformers caches M-RoPE offsets between calls; a fresh pass recomputes
        if input_offsets is not None:
            if input_ids is None or inputs_embeds is not None:
                raise ValueError("Backbone.forward: input_offsets are added to the embeddings of input_ids; pass "
                                 "input_ids and no inputs_embeds")
            if tuple(input_offsets.shape) != (*input_ids.shape, self.hidden_size):
                raise ValueError(f"Backbone.forward: input_offsets must be {(*input_ids.shape, self.hidden_size)}, "
                                 f"got {tuple(input_offsets.shape)}")
            if mm_token_type_ids is None and image_grid_thw is not None:
                mm_token_type_ids = self.processor.mm_token_type_ids(input_ids)
            if position_ids is None and cache is None:  # from the ids, as transformers would (it sees embeddings only)
                position_ids, inner.rope_deltas = self.rope_index(input_ids, image_grid_thw, attention_mask)
            emb = self.embed(input_ids)
            inputs_embeds = emb + input_offsets.to(emb.dtype)
            # transformers' VL models take input_ids or inputs_embeds, not both (Qwen3-VL raises); the image
            # placeholders are then found by their embedding, which the zero offset there leaves intact
            input_ids = None
        if mm_token_type_ids is None and input_ids is not None and image_grid_thw is not None:
            mm_token_type_ids = self.processor.mm_token_type_ids(input_ids)
        if position_ids is None and cache is None and self.spatial_grid is not None and input_ids is not None:
            position_ids, _ = self.rope_index(input_ids, image_grid_thw, attention_mask)
        kwargs = {}
        if cache is not None:
            kwargs["cache"] = cache
            if position_ids is None and cache.get_seq_length() > 0:
                x = input_ids if input_ids is not None else inputs_embeds
                position_ids = self._continued_positions(cache, attention_mask, x.shape[0], x.shape[1])
        out = inner(input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids,
                    inputs_embeds=inputs_embeds, pixel_values=pixel_values, image_grid_thw=image_grid_thw,
                    mm_token_type_ids=mm_token_type_ids, use_cache=use_cache, **kwargs)
        hidden = out.last_hidden_state  # (B, T, D)
        logits = None
        if compute_logits:
            logits = self.lm_logits(hidden[:, -logits_to_keep:] if logits_to_keep else hidden)
        return BackboneOutput(hidden_states=hidden, logits=logits, cache=getattr(out, "cache", None))

    def _continued_positions(self, cache, attention_mask: torch.Tensor | None, batch: int, n: int) -> torch.Tensor:
        """M-RoPE positions (3, B, n) of n new text tokens after a cached prefix (all three axes equal).

        Text after the prompt advances all axes together from the prompt's offset (rope_deltas,
        stored by the prefill); with an attention_mask (B, past + n) padding is skipped.
        """
        if attention_mask is not None:
            pos = (attention_mask.long().cumsum(-1) - 1).clamp_min(0)[:, -n:]
        else:
            past = cache.get_seq_length()
            pos = torch.arange(past, past + n, device=self.hf_model.device).expand(batch, n)
        deltas = self.hf_model.model.rope_deltas
        if deltas is not None:
            pos = pos + deltas.to(pos.device).view(-1, 1).expand(batch, 1)
        return pos.unsqueeze(0).expand(3, batch, n)

    def rope_index(self, input_ids: torch.Tensor, image_grid_thw: torch.Tensor | None = None,
                   attention_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """M-RoPE positions (3, B, T) of a sequence and the per-row offset (B, 1) that continues them.

        With `spatial_grid` set, the `<bev_*>` cells after `<bev>` and `<world>` take the grid
        layout of positions.py (text positions and the offset are unchanged).
        """
        pos, deltas = self.hf_model.model.get_rope_index(input_ids, mm_token_type_ids=self.processor.mm_token_type_ids(input_ids),
                                                         image_grid_thw=image_grid_thw, attention_mask=attention_mask)
        if self.spatial_grid is not None:
            pos = grid_position_ids(pos, input_ids, self.vocab.marker_id(BEV_OPEN), self.vocab.marker_id(WORLD_OPEN),
                                    self.spatial_grid)
        return pos, deltas

    # -- parameters ---------------------------------------------------------------------------

    def effective_token_matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The (V, D) input embedding and LM head matrices the forward pass uses (trained rows swapped in)."""
        return _effective_weight(self.get_input_embeddings()), _effective_weight(self.hf_model.lm_head)

    def trainable_parameter_counts(self) -> dict[str, int]:
        """Trainable parameters per part (see `count_by_part`), plus the vocabulary matrix size for scale."""
        counts = count_by_part(self.model)
        counts["vocab_matrix"] = self.num_embeddings * self.hidden_size
        return counts

    # -- persistence --------------------------------------------------------------------------

    # PreTrained (pretrained.py), atomic: <dir>.tmp renamed into place (it also fixes the 0600 modes
    # transformers / peft write):
    #     backbone.json   {"format", "class", "config": VLMConfig, "vocab": SpatialVocab | null}
    #     processor/      tokenizer (with the added tokens) + image processor
    #     adapter/        peft adapter: LoRA, modules_to_save, token-row deltas (when any trains)
    #     base/           tiny models only: the random base weights (real ones stay at pretrained_path)
    config_class = VLMConfig
    meta_name = "backbone.json"
    legacy_formats = (LEGACY_FORMAT,)

    @property
    def config(self) -> VLMConfig:
        return self.cfg

    def pretrained_state(self) -> None:
        return None  # the weights are the adapter's and the base's (parts)

    def pretrained_extra(self) -> dict:
        return {"vocab": self.vocab.to_dict() if self.vocab is not None else None}

    def save_parts(self, directory: Path) -> None:
        self.processor.save_pretrained(directory / "processor")
        if self.is_peft:
            self.model.save_pretrained(str(directory / "adapter"), save_embedding_layers=False)
        if self.cfg.is_tiny:
            base = copy.deepcopy(self.model).unload() if self.is_peft else self.model
            base.save_pretrained(str(directory / "base"))

    @classmethod
    def from_pretrained(cls, directory: str | Path, trainable: bool = False,
                        pretrained_path: str | None = None) -> Backbone:
        """Rebuild a saved backbone; `trainable` keeps the adapter trainable; `pretrained_path` relocates the checkpoint."""
        return super().from_pretrained(directory, trainable=trainable, pretrained_path=pretrained_path)

    @classmethod
    def from_config(cls, cfg: VLMConfig, meta: dict, directory: Path, trainable: bool = False,
                    pretrained_path: str | None = None) -> Backbone:
        from transformers import AutoImageProcessor, AutoTokenizer

        if pretrained_path is not None:
            cfg = dataclasses.replace(cfg, pretrained_path=pretrained_path)
        tokenizer = AutoTokenizer.from_pretrained(str(check_library_dir(directory / "processor", TOKENIZER_FILES)),
                                                  local_files_only=True)
        if cfg.is_tiny:
            model = _from_pretrained(cfg, directory / "base")
            image_processor = AutoImageProcessor.from_pretrained(str(directory / "processor"), local_files_only=True,
                                                                 backend="pil")
            processor = VLMProcessor(tokenizer, image_processor)
        else:
            model = _from_pretrained(cfg, Path(cfg.pretrained_path))
            processor = load_processor(cfg.pretrained_path, tokenizer, cfg.image_min_pixels, cfg.image_max_pixels)
        vocab = None
        if meta.get("vocab") is not None:
            v = meta["vocab"]
            vocab = SpatialVocab.from_tokenizer(tokenizer, v["num_codes"], v["base_vocab_size"], list(v["markers"]))
            if vocab.to_dict() != v:
                raise ValueError(f"{directory}: saved vocabulary {v} differs from its tokenizer's {vocab.to_dict()}")
            if not cfg.is_tiny:
                init_new_rows(model, vocab)  # the checkpoint lacks the rows; same deterministic init as at build
        model.requires_grad_(False)
        if (directory / "adapter").is_dir():
            from peft import PeftModel

            if trainable:
                _enable_gradient_checkpointing(model, cfg)
            adapter = check_library_dir(directory / "adapter", ("adapter_config.json", "adapter_model.safetensors"))
            model = PeftModel.from_pretrained(model, str(adapter), is_trainable=trainable)
            if trainable:
                unfreeze_full_lm(model, cfg)
        if not trainable:
            model.eval()
        return cls(cfg, model, tokenizer, processor, vocab)


def _effective_weight(module: nn.Module) -> torch.Tensor:
    adapter = getattr(module, "token_adapter", None)
    if adapter is not None:
        return adapter.get_merged_weights(adapter.active_adapters)
    return module.weight


def count_by_part(model: nn.Module) -> dict[str, int]:
    """Trainable parameters by part: lora_lm, lora_vision, lora_projector, projector_full, vision_full,
    lm_full (decoder layers' base weights, `language_model: full`), token_rows, other, total."""
    counts = dict.fromkeys(("lora_lm", "lora_vision", "lora_projector", "projector_full", "vision_full",
                            "lm_full", "token_rows", "other"), 0)
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        projector = any(f"visual.{n}" in name for n in PROJECTOR_NAMES)
        if "trainable_tokens_delta" in name:
            part = "token_rows"
        elif "lora_" in name:
            part = "lora_projector" if projector else "lora_vision" if "visual." in name else "lora_lm"
        elif "modules_to_save" in name:
            part = "projector_full" if projector else "vision_full" if "visual." in name else "other"
        elif LM_LAYERS in name:
            part = "lm_full"
        else:
            part = "other"
        counts[part] += p.numel()
    counts["total"] = sum(counts.values())
    return counts


# -- building ---------------------------------------------------------------------------------

def build_backbone(cfg: VLMConfig, num_codes: int = 0) -> Backbone:
    """Load (or build tiny) the model, add `num_codes` spatial tokens (0: none), set up what trains."""
    model, tokenizer, processor = load_base(cfg)
    vocab = add_spatial_tokens(tokenizer, model, num_codes) if num_codes else None
    model = apply_training_setup(model, cfg, vocab)
    return Backbone(cfg, model, tokenizer, processor, vocab)


def load_base(cfg: VLMConfig):
    """(transformers model, tokenizer, VLMProcessor) before any vocabulary change or peft."""
    if cfg.is_tiny:
        tokenizer = build_tiny_tokenizer(cfg.tiny.text_vocab_size)
        t = cfg.tiny
        _, model_cls = family_classes(cfg.family)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            model = model_cls._from_config(tiny_hf_config(cfg.family, t, tokenizer),
                                           attn_implementation=cfg.attn_implementation,
                                           dtype=_torch_dtype(cfg.dtype))
        image_processor = tiny_image_processor(t.patch_size, t.temporal_patch_size, t.spatial_merge_size,
                                               cfg.image_min_pixels or t.min_pixels, cfg.image_max_pixels or t.max_pixels)
        return model, tokenizer, VLMProcessor(tokenizer, image_processor)
    from transformers import AutoTokenizer

    path = Path(cfg.pretrained_path)
    model = _from_pretrained(cfg, path)
    tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    return model, tokenizer, load_processor(path, tokenizer, cfg.image_min_pixels, cfg.image_max_pixels)


def _from_pretrained(cfg: VLMConfig, path: Path):
    """`model_class.from_pretrained(path, local_files_only=True)` with one-line errors for bad paths."""
    config_file = path / "config.json"
    if not config_file.is_file():
        what = "no such directory" if not path.is_dir() else "no config.json in it"
        raise FileNotFoundError(f"VLM checkpoint {str(path)!r}: {what} (weights load from local disk only, "
                                "nothing is downloaded)")
    check_library_dir(path)  # its JSON files and safetensors headers, which transformers reports without a file name
    model_type = read_json(config_file, dict).get("model_type")
    if model_type != FAMILIES[cfg.family].model_type:
        raise ValueError(f"VLM checkpoint {str(path)!r} is a {model_type!r} model, but VLMConfig.family="
                         f"{cfg.family!r} expects {FAMILIES[cfg.family].model_type!r}")
    _, model_cls = family_classes(cfg.family)
    return model_cls.from_pretrained(str(path), local_files_only=True, dtype=_torch_dtype(cfg.dtype),
                                     attn_implementation=cfg.attn_implementation)


def _mrope_section(rotary_dim: int) -> list[int]:
    """(t, h, w) frequency counts of M-RoPE for a rotary width (Qwen's ~ 1/4 : 3/8 : 3/8 split)."""
    half = rotary_dim // 2
    hw = max(1, half * 3 // 8)
    return [half - 2 * hw, hw, hw]


def tiny_hf_config(family: str, t, tokenizer):
    """The transformers config of a tiny random model of `family` sized by TinyVLMConfig `t`."""
    config_cls, _ = family_classes(family)
    ids = {"image_token_id": tokenizer.convert_tokens_to_ids(IMAGE_PAD),
           "video_token_id": tokenizer.convert_tokens_to_ids(VIDEO_PAD),
           "vision_start_token_id": tokenizer.convert_tokens_to_ids(VISION_START),
           "vision_end_token_id": tokenizer.convert_tokens_to_ids(VISION_END)}
    text = {"vocab_size": len(tokenizer), "hidden_size": t.hidden_size, "intermediate_size": t.intermediate_size,
            "num_hidden_layers": t.num_layers, "num_attention_heads": t.num_heads, "num_key_value_heads": t.num_kv_heads,
            "max_position_embeddings": t.max_position_embeddings, "tie_word_embeddings": t.tie_word_embeddings,
            "pad_token_id": tokenizer.pad_token_id, "eos_token_id": tokenizer.eos_token_id}
    vision = {"depth": t.vision_depth, "hidden_size": t.vision_hidden_size, "num_heads": t.vision_num_heads,
              "intermediate_size": t.vision_intermediate_size, "patch_size": t.patch_size,
              "temporal_patch_size": t.temporal_patch_size, "spatial_merge_size": t.spatial_merge_size,
              "out_hidden_size": t.hidden_size}
    if family == "qwen3_5":
        text.update(head_dim=t.head_dim, linear_num_key_heads=t.linear_num_key_heads,
                    linear_num_value_heads=t.linear_num_value_heads, linear_key_head_dim=t.linear_head_dim,
                    linear_value_head_dim=t.linear_head_dim, linear_conv_kernel_dim=4,
                    layer_types=["full_attention" if (i + 1) % t.full_attention_interval == 0 else "linear_attention"
                                 for i in range(t.num_layers)],
                    rope_parameters={"rope_type": "default", "rope_theta": 1e7,
                                     "partial_rotary_factor": min(t.rotary_dim, t.head_dim) / t.head_dim,
                                     "mrope_section": _mrope_section(min(t.rotary_dim, t.head_dim)),
                                     "mrope_interleaved": True})
        vision.update(num_position_embeddings=t.vision_position_grid ** 2)
    elif family == "qwen3_vl":
        text.update(head_dim=t.head_dim,
                    rope_parameters={"rope_type": "default", "rope_theta": 5e6,
                                     "mrope_section": _mrope_section(t.head_dim), "mrope_interleaved": True})
        vision.update(num_position_embeddings=t.vision_position_grid ** 2,
                      deepstack_visual_indexes=[t.vision_depth // 2] if t.num_layers > 1 else [])
    elif family == "qwen2_5_vl":
        text.update(bos_token_id=None,
                    rope_parameters={"rope_type": "default", "rope_theta": 1e6,
                                     "mrope_section": _mrope_section(t.hidden_size // t.num_heads)})
        vision.update(window_size=t.vision_window_size, fullatt_block_indexes=[t.vision_depth - 1], hidden_act="silu")
    else:
        raise ValueError(f"unknown VLM family {family!r}")
    return config_cls(text_config=text, vision_config=vision, tie_word_embeddings=t.tie_word_embeddings, **ids)


# -- what trains ------------------------------------------------------------------------------

def lora_target_modules(model: nn.Module, cfg: VLMConfig) -> list[str]:
    """Full names of the nn.Linear layers that get LoRA, per the config's part modes."""
    lm_leaves, vision_leaves = set(cfg.lora.lm_target_modules), set(cfg.lora.vision_target_modules)
    projector_prefixes = tuple(f"{VISUAL}.{n}." for n in PROJECTOR_NAMES)
    names = []
    for name, module in model.named_modules():
        if not isinstance(module, nn.Linear):
            continue
        leaf = name.rsplit(".", 1)[-1]
        if name.startswith(LM_LAYERS):
            take = cfg.language_model in ("lora", "full") and leaf in lm_leaves
        elif name.startswith(VISION_BLOCKS):
            take = cfg.vision_encoder == "lora" and leaf in vision_leaves
        elif name.startswith(projector_prefixes):
            take = cfg.projector == "lora"
        else:
            take = False
        if take:
            names.append(name)
    return names


def full_trained_modules(model: nn.Module, cfg: VLMConfig) -> list[str]:
    """Full names of the modules trained in full (peft `modules_to_save`): the projector and/or the ViT."""
    visual = model.get_submodule(VISUAL)
    names = []
    for child_name, child in visual.named_children():
        is_projector = child_name in PROJECTOR_NAMES
        if not (cfg.projector == "full" if is_projector else cfg.vision_encoder == "full"):
            continue
        if not any(True for _ in child.parameters()):
            continue
        if isinstance(child, nn.ModuleList):  # a wrapper around a ModuleList would break its iteration
            names += [f"{VISUAL}.{child_name}.{i}" for i in range(len(child))]
        else:
            names.append(f"{VISUAL}.{child_name}")
    return names


def _enable_gradient_checkpointing(model: nn.Module, cfg: VLMConfig) -> None:
    if cfg.gradient_checkpointing:
        model.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
        model.enable_input_require_grads()  # frozen embeddings: checkpointed LoRA layers still need grad inputs


def apply_training_setup(model: nn.Module, cfg: VLMConfig, vocab: SpatialVocab | None) -> nn.Module:
    """Freeze `model`, then wrap it in the peft adapter the config asks for (unchanged when all is frozen)."""
    model.requires_grad_(False)
    if not cfg.uses_lora:
        return model
    from peft import LoraConfig, get_peft_model

    targets = lora_target_modules(model, cfg)
    if not targets:
        raise ValueError(f"no nn.Linear matches the LoRA targets of {cfg.family} ({cfg.language_model=}, "
                         f"{cfg.vision_encoder=}, {cfg.projector=}, {cfg.lora.lm_target_modules=})")
    token_indices = None
    if cfg.train_new_token_rows and vocab is not None:
        ids = vocab.new_token_ids
        token_indices = {"embed_tokens": ids, "lm_head": ids}  # peft ties the two when the weights are tied
    peft_cfg = LoraConfig(r=cfg.lora.r, lora_alpha=cfg.lora.alpha, lora_dropout=cfg.lora.dropout, bias="none",
                          target_modules=targets, modules_to_save=full_trained_modules(model, cfg) or None,
                          trainable_token_indices=token_indices)
    _enable_gradient_checkpointing(model, cfg)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed + 1)  # LoRA A matrices (B starts at zero)
        model = get_peft_model(model, peft_cfg)
    return unfreeze_full_lm(model, cfg)


def unfreeze_full_lm(model: nn.Module, cfg: VLMConfig) -> nn.Module:
    """`language_model: full` (tiny backbones): the decoder layers' base weights train too (configuration.py)."""
    if cfg.language_model == "full":
        for name, p in model.named_parameters():
            if LM_LAYERS in name and "lora_" not in name:
                p.requires_grad_(True)
    return model


def trainable_parameter_budget(cfg: VLMConfig, hf_config, num_new_tokens: int) -> dict[str, int]:
    """Trainable parameters per part of `cfg`'s setup on a model of `hf_config`, from the config alone.

    The model is built on the meta device (no memory, no weights) and wrapped exactly as
    `apply_training_setup` does, with `num_new_tokens` rows (e.g. K + 7 markers) trained at
    the end of its vocabulary. Also returns "all" (every parameter) and "vocab_matrix" (V x D).
    """
    _, model_cls = family_classes(cfg.family)
    with torch.device("meta"):
        model = model_cls._from_config(hf_config)
        rows = model.get_input_embeddings().weight.shape[0]
        total = sum(p.numel() for p in model.parameters())  # tied matrices counted once
        vocab = None
        if num_new_tokens:
            vocab = SpatialVocab(num_codes=num_new_tokens, bev_start=rows - num_new_tokens, markers={},
                                 base_vocab_size=rows - num_new_tokens)
        counts = count_by_part(apply_training_setup(model, cfg, vocab))
    counts["all"] = total
    counts["vocab_matrix"] = rows * int(hf_config.get_text_config().hidden_size)
    return counts
