"""Configuration of the vision-language backbone (paper Sec. 3.3, Stage 2 of Sec. 3.4).

    cfg = VLMConfig()                                        # tiny random Qwen3.5-VL (tests, demo)
    cfg = VLMConfig(pretrained_path="/models/Qwen3.5-2B")    # a real checkpoint on local disk

What trains follows the paper's Stage 2 ("the vision encoder and language model are fine-tuned
efficiently, while the specialized projection, classification, and diffusion heads are fully
updated"), one config value per part:

    part              what it is                                     default   choices
    language_model    the decoder layers of the LM                   "lora"    lora | full (tiny) | frozen
    vision_encoder    the ViT blocks (patch embedding stays frozen)  "lora"    lora | full | frozen
    projector         the vision->LM patch merger(s)                 "full"    full | lora | frozen
    new token rows    rows of <bev_k> and the segment markers in     trained   (train_new_token_rows)
                      the input embedding and LM head (peft's
                      `trainable_token_indices`; old rows frozen)

The projector is the VLM's own "specialized projection" and is fully trained by default; the
world model's residual heads and the diffusion planner live outside the backbone and are always
fully trained. A full fine-tune of a pretrained LM (the whole 0.5 B-parameter vocabulary
matrix included) is not a choice: it is not the paper's recipe. `language_model: full` exists
for the tiny RANDOM backbones only: LoRA adapts what pretraining learned, and a random frozen
base has learned nothing, so a CPU run that asks whether the method learns trains the decoder
layers themselves (their base weights, beside the LoRA branch, which then adds nothing but
starts at zero; the vocabulary matrices still train only their new rows). Real checkpoints
reject it (their base is not saved with the run).
"""

from __future__ import annotations

from dataclasses import dataclass, field

VLM_FAMILIES = ("qwen3_5", "qwen3_vl", "qwen2_5_vl")
LM_MODES = ("lora", "full", "frozen")
VISION_MODES = ("lora", "full", "frozen")
PROJECTOR_MODES = ("full", "lora", "frozen")
DTYPES = ("float32", "bfloat16", "float16")

# Leaf names of the nn.Linear layers LoRA adapts by default. LM: attention (q/k/v/o), Qwen3.5's
# Gated DeltaNet projections (in_proj_qkv, in_proj_z, out_proj; in_proj_a/b are H_v-wide gate
# projections, too narrow for a rank-r update to matter) and the SwiGLU MLP. Vision: the ViT
# blocks' attention and MLP (Qwen3 families name the MLP linear_fc1/2, Qwen2.5-VL gate/up/down).
DEFAULT_LM_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "in_proj_qkv", "in_proj_z", "out_proj",
                      "gate_proj", "up_proj", "down_proj")
DEFAULT_VISION_TARGETS = ("qkv", "proj", "linear_fc1", "linear_fc2", "gate_proj", "up_proj", "down_proj")


@dataclass(frozen=True)
class LoRASettings:
    """peft LoRA hyper-parameters (the paper gives none; these are common VLM SFT values).

    r: rank of the update B A.
    alpha: scaling numerator; the update is (alpha / r) B A.
    dropout: dropout on the LoRA branch input (training only).
    lm_target_modules: leaf names of the LM's nn.Linear layers that get LoRA (under
        model.language_model.layers.*).
    vision_target_modules: leaf names of the ViT blocks' nn.Linear layers that get LoRA (under
        model.visual.blocks.*), when vision_encoder == "lora".
    """

    r: int = 16
    alpha: float = 32.0
    dropout: float = 0.05
    lm_target_modules: tuple[str, ...] = DEFAULT_LM_TARGETS
    vision_target_modules: tuple[str, ...] = DEFAULT_VISION_TARGETS

    def __post_init__(self) -> None:
        object.__setattr__(self, "lm_target_modules", tuple(self.lm_target_modules))
        object.__setattr__(self, "vision_target_modules", tuple(self.vision_target_modules))
        if self.r < 1:
            raise ValueError(f"LoRASettings: {self.r=} must be >= 1")
        if not self.alpha > 0:
            raise ValueError(f"LoRASettings: {self.alpha=} must be > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"LoRASettings: {self.dropout=} must be in [0, 1)")
        if not self.lm_target_modules:
            raise ValueError(f"LoRASettings: {self.lm_target_modules=} must name at least one module")


@dataclass(frozen=True)
class TinyVLMConfig:
    """Sizes of the random-initialised model built when `VLMConfig.pretrained_path` is None.

    The defaults (4 layers, 256 wide: the demo's backbone, a few M parameters) run on a CPU;
    tests shrink them further. The same fields serve the three families; family-only fields
    are marked.

    hidden_size / num_layers / intermediate_size: the LM decoder (D, layers, SwiGLU width).
    num_heads / num_kv_heads: full-attention query / key-value heads (GQA).
    head_dim: per-head width of full attention (Qwen3 families; Qwen2.5-VL uses
        hidden_size // num_heads). M-RoPE sections are derived from it.
    rotary_dim: qwen3_5 only: channels of each head that rotate (at most head_dim). Qwen3.5
        rotates a quarter of its 256-wide heads, i.e. 64 channels; the default gives the
        tiny model the same 64 (32 frequencies), where a quarter of 64 (16 channels) would
        leave the grid's w axis two frequencies of at most 0.018 rad per cell.
    full_attention_interval: qwen3_5 only: every n-th layer is full attention, the others
        Gated DeltaNet (linear attention), the real models' 3:1 pattern for n = 4.
    linear_num_key_heads / linear_num_value_heads / linear_head_dim: qwen3_5 only: Gated
        DeltaNet heads and their key = value width.
    vision_depth / vision_hidden_size / vision_num_heads / vision_intermediate_size: the ViT.
    patch_size: ViT patch side, pixels. temporal_patch_size: frames per patch (an image is
        repeated to fill it). spatial_merge_size: m, m x m patches merge into one LM token, so
        an image of grid (t, h, w) patches takes t*h*w / m^2 tokens.
    vision_position_grid: qwen3_5 / qwen3_vl: side of the learned square table of ViT position
        embeddings (bilinearly resampled to each image's grid).
    vision_window_size: qwen2_5_vl only: window-attention side, pixels (a multiple of
        patch_size * spatial_merge_size).
    text_vocab_size: BPE vocabulary of the locally built tokenizer before its special tokens.
    max_position_embeddings: RoPE table length of the LM.
    tie_word_embeddings: LM head shares the input embedding (Qwen3.5-2B does).
    min_pixels / max_pixels: image processor bounds: images are resized (aspect kept) so that
        their area lies in [min, max] and both sides are multiples of patch*merge.
    """

    hidden_size: int = 256
    num_layers: int = 4
    intermediate_size: int = 512
    num_heads: int = 4
    num_kv_heads: int = 2
    head_dim: int = 64
    rotary_dim: int = 64
    full_attention_interval: int = 4
    linear_num_key_heads: int = 2
    linear_num_value_heads: int = 4
    linear_head_dim: int = 32
    vision_depth: int = 2
    vision_hidden_size: int = 64
    vision_num_heads: int = 2
    vision_intermediate_size: int = 128
    patch_size: int = 8
    temporal_patch_size: int = 2
    spatial_merge_size: int = 2
    vision_position_grid: int = 16
    vision_window_size: int = 32
    text_vocab_size: int = 1024
    max_position_embeddings: int = 8192
    tie_word_embeddings: bool = True
    min_pixels: int = 32 * 32
    max_pixels: int = 256 * 256

    def __post_init__(self) -> None:
        for name in ("hidden_size", "num_layers", "intermediate_size", "num_heads", "num_kv_heads", "head_dim", "rotary_dim",
                     "full_attention_interval", "linear_num_key_heads", "linear_num_value_heads", "linear_head_dim",
                     "vision_depth", "vision_hidden_size", "vision_num_heads", "vision_intermediate_size",
                     "patch_size", "temporal_patch_size", "spatial_merge_size", "vision_position_grid",
                     "vision_window_size", "max_position_embeddings", "min_pixels", "max_pixels"):
            if getattr(self, name) < 1:
                raise ValueError(f"TinyVLMConfig: {name}={getattr(self, name)} must be >= 1")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"TinyVLMConfig: {self.num_heads=} must be a multiple of {self.num_kv_heads=}")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"TinyVLMConfig: {self.hidden_size=} must be a multiple of {self.num_heads=}")
        if self.linear_num_value_heads % self.linear_num_key_heads:
            raise ValueError(f"TinyVLMConfig: {self.linear_num_value_heads=} must be a multiple of "
                             f"{self.linear_num_key_heads=}")
        if self.vision_hidden_size % self.vision_num_heads:
            raise ValueError(f"TinyVLMConfig: {self.vision_hidden_size=} must be a multiple of {self.vision_num_heads=}")
        # Qwen3.5 rotates a quarter of each head (partial_rotary_factor 0.25); M-RoPE needs >= 3 frequencies.
        if self.head_dim % 8 or self.head_dim < 32:
            raise ValueError(f"TinyVLMConfig: {self.head_dim=} must be a multiple of 8 and >= 32 (M-RoPE sections)")
        if (self.hidden_size // self.num_heads) % 2 or self.hidden_size // self.num_heads < 8:
            raise ValueError(f"TinyVLMConfig: hidden_size // num_heads = {self.hidden_size // self.num_heads} must be "
                             "even and >= 8 (Qwen2.5-VL's M-RoPE)")
        if self.vision_window_size % (self.patch_size * self.spatial_merge_size):
            raise ValueError(f"TinyVLMConfig: {self.vision_window_size=} must be a multiple of patch_size * "
                             f"spatial_merge_size = {self.patch_size * self.spatial_merge_size}")
        if self.text_vocab_size < 300:
            raise ValueError(f"TinyVLMConfig: {self.text_vocab_size=} must be >= 300 (256 byte symbols + merges)")
        factor = self.patch_size * self.spatial_merge_size
        if self.min_pixels < factor * factor or self.max_pixels < self.min_pixels:
            raise ValueError(f"TinyVLMConfig: need {factor * factor} <= {self.min_pixels=} <= {self.max_pixels=}")


@dataclass(frozen=True)
class VLMConfig:
    """The backbone: which model, from where, and which parts train.

    family: "qwen3_5" (Qwen3.5-VL, the paper's, default) | "qwen3_vl" | "qwen2_5_vl".
    pretrained_path: a local checkpoint directory (config.json + safetensors + tokenizer +
        preprocessor_config.json) loaded with `from_pretrained(..., local_files_only=True)`;
        None builds the tiny random model of `tiny` with a locally built tokenizer. Nothing is
        ever downloaded.
    tiny: sizes of that tiny model (ignored with a pretrained_path).
    dtype: parameter dtype ("bfloat16" for real weights on a GPU; the tiny model is float32).
    attn_implementation: transformers attention backend ("sdpa", "eager", "flash_attention_2").
    image_min_pixels / image_max_pixels: override the image processor's area bounds (None:
        the checkpoint's preprocessor_config.json, or the tiny model's).
    language_model / vision_encoder / projector: "lora" | "full" | "frozen", see the module
        docstring for which part accepts which.
    train_new_token_rows: train the embedding and LM-head rows of the tokens
        `add_spatial_tokens` adds (and only those rows).
    lora: LoRA hyper-parameters.
    gradient_checkpointing: recompute activations in the backward pass (memory for time).
    seed: torch seed of every random initialisation the backbone makes (the tiny model's
        weights, the LoRA A matrices): the same config builds the same backbone.
    """

    family: str = "qwen3_5"
    pretrained_path: str | None = None
    tiny: TinyVLMConfig = field(default_factory=TinyVLMConfig)
    dtype: str = "float32"
    attn_implementation: str = "sdpa"
    image_min_pixels: int | None = None
    image_max_pixels: int | None = None
    language_model: str = "lora"
    vision_encoder: str = "lora"
    projector: str = "full"
    train_new_token_rows: bool = True
    lora: LoRASettings = field(default_factory=LoRASettings)
    gradient_checkpointing: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if self.family not in VLM_FAMILIES:
            raise ValueError(f"VLMConfig: {self.family=} must be one of {VLM_FAMILIES}")
        if self.pretrained_path is not None and not self.pretrained_path:
            raise ValueError(f"VLMConfig: {self.pretrained_path=} must be a directory or None (tiny model)")
        if self.dtype not in DTYPES:
            raise ValueError(f"VLMConfig: {self.dtype=} must be one of {DTYPES}")
        if self.language_model not in LM_MODES:
            raise ValueError(f"VLMConfig: {self.language_model=} must be one of {LM_MODES}")
        if self.language_model == "full" and not self.is_tiny:
            raise ValueError(f"VLMConfig: language_model='full' is for tiny random backbones only (got pretrained_path="
                             f"{self.pretrained_path!r}); a pretrained LM trains with 'lora'")
        if self.vision_encoder not in VISION_MODES:
            raise ValueError(f"VLMConfig: {self.vision_encoder=} must be one of {VISION_MODES}")
        if self.projector not in PROJECTOR_MODES:
            raise ValueError(f"VLMConfig: {self.projector=} must be one of {PROJECTOR_MODES}")
        for name in ("image_min_pixels", "image_max_pixels"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"VLMConfig: {name}={v} must be >= 1 or None")
        if (self.image_min_pixels is not None and self.image_max_pixels is not None
                and self.image_max_pixels < self.image_min_pixels):
            raise ValueError(f"VLMConfig: {self.image_max_pixels=} must be >= {self.image_min_pixels=}")
        # peft carries full-trained parts (modules_to_save) and token rows (trainable_token_indices)
        # on a LoRA adapter, so one part must be LoRA whenever anything is to train.
        trains = self.vision_encoder == "full" or self.projector == "full" or self.train_new_token_rows
        if trains and not self.uses_lora:
            raise ValueError(f"VLMConfig: {self.vision_encoder=}, {self.projector=}, {self.train_new_token_rows=} need "
                             f"at least one of language_model / vision_encoder / projector = 'lora' (got "
                             f"{self.language_model=}); or freeze everything")

    @property
    def uses_lora(self) -> bool:
        return self.language_model in ("lora", "full") or "lora" in (self.vision_encoder, self.projector)

    @property
    def is_tiny(self) -> bool:
        return self.pretrained_path is None
