"""The decoupled TPS-Drive model at training time (paper Sec. 3.3, Eq. 3 and 5; Stage 2 of Sec. 3.4).

One concept over ~650 lines: `TPSDriveModel` (its config, the residual heads, the losses of Eq. 3 / 5, save /
load); the sequence is prompt.py's, the decode decoding/, the planner planner/.

    cfg = WorldModelConfig(num_codes=K, num_cells=N, num_residual_levels=L - 1, residual_codebook_size=K_l,
                           planner=PlannerConfig(cond_dim=D))   # through TPSDriveConfig the sizes follow the tokenizer
    model = TPSDriveModel(cfg)                        # builds the backbone with K spatial tokens
    model.fit_planner_normalizer(train_trajectories)  # (M, 8, 3), once, before L_plan
    batch = model.builder.collate(seqs, residual_codes=res, trajectory=traj)
    out = model(batch)                                # {loss, l_scene, l_world, l_world_primary, l_world_residual,
                                                      #  l_plan, l_markers}, each a () tensor
    model.save_pretrained(d); TPSDriveModel.from_pretrained(d)

Which hidden state does what (labels aligned with input_ids, see prompt.py)::

    position      p-1                       p = world_positions[n]          p+1
    input token   z(1)_{n-1} (or <world>)   z(1)_n                          z(1)_{n+1} (or </world>)
    hidden h      --predicts z(1)_n-->      --residual heads g_l--> z(l)_n
                                            --predicts z(1)_{n+1}-->

The primary code of cell n is predicted, autoregressively, by the state one position before
the code (the usual causal-LM shift). Its residual codes z(l)_n, l = 2..L, are predicted in
parallel by the heads g_l from the state AT the code (`residual_source_positions`): that state
has just read z(1)_n, so the heads refine a code the model has committed to, exactly what is
available during decoding (the state after feeding the sampled z(1)_n).

Losses (every CE a mean over the supervised tokens of the batch; Eq. 3 writes sums, the mean
per token keeps the weights independent of N and of the scene length):

    l_scene          CE of the scene tokens (full vocabulary: they are ordinary text tokens)
    l_world_primary  CE of the N future primary codes, over the K `<bev_k>` logits by default
    l_world_residual sum over the L-1 levels of the CE of g_l (each a mean over cells)
    l_world          l_world_primary + lambda_res * l_world_residual                  (Eq. 3)
    l_plan           denoising loss of the planner on the GT trajectory (8 poses)      (Eq. 5)
    l_markers        CE of the supervised structural tokens (</scene> <world> </world> <action>)
    loss             lambda_scene l_scene + lambda_world l_world + lambda_plan l_plan + lambda_markers l_markers

Primary-code logits (`primary_logits`): "spatial" (default) scores the K `<bev_k>` rows of the
LM head only, i.e. CE under the distribution the constrained decoder samples from inside
`<world>` (so the training NLL is the policy likelihood Stage 3's GRPO uses), and never forms
(B, N, V) logits (N = 625, V = 248k at 2B scale: 155 M logits per sample); "full" is the plain
VLM objective over the whole vocabulary (it also pushes text logits down at world positions,
which the constrained decoder never needs).

Planner condition f_t = hidden states at [world_positions, scene span, action positions]
(COND_POSITIONS, per row packed, padded under COND_MASK) -> (B, S, D); with
`planner.ego_dim` (TPS-Drive*: set it with `prompt.ego_status`) the planner also reads the
batch's EGO_STATUS (B, 5) as one embedded memory token, and with `planner_command` (default)
the batch's COMMAND (B,) as another (`planner_inputs`). With
`detach_planner_condition` (default, the paper trains the planner "independently of the
backbone") L_plan trains the planner only.

Scheduled sampling (`scheduled_sampling` = p > 0, training mode only; the parallel variant of
Duckworth et al., 2019): a first no-grad pass of the same batch gives the model's argmax of
every future primary code given the TRUE previous cells; each world INPUT token is then
replaced by that prediction with probability p and the losses are computed on a second pass
over the mixed sequence. The primary targets stay the true codes (labels are separate from
input_ids), so the model learns to forecast cell n from the current map when the cells before
it are its own, possibly wrong, codes: what a free-running decode of N = 625 cells feeds it.
Without it a greedy decode drifts into a few frequent codes (the README's diagnosis). The
residual CE skips the replaced cells (their targets refine the true primary code, not the
fed one). Cost: one extra forward without gradient per step.

Only the LM head rows at the positions that are scored are multiplied (`compute_logits=False`
in the backbone pass): the forward never computes (B, T, V) logits.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..constants import COMMANDS
from ..fileio import read_safetensors, write_safetensors
from ..keys import (
    ATTENTION_MASK,
    COMMAND,
    COND_MASK,
    COND_POSITIONS,
    CURRENT_MOTION,
    CURRENT_RESIDUAL_CODES,
    EGO_STATUS,
    IMAGE_GRID_THW,
    INPUT_IDS,
    LABELS,
    MARKER_MASK,
    MARKER_POSITIONS,
    OUT_LOSS,
    OUT_L_MARKERS,
    OUT_L_PLAN,
    OUT_L_SCENE,
    OUT_L_WORLD,
    OUT_L_WORLD_PRIMARY,
    OUT_L_WORLD_RESIDUAL,
    PIXEL_VALUES,
    PLANNER_EGO,
    PLANNER_SEGMENTS,
    RESIDUAL_CODES,
    SCENE_MASK,
    SCENE_POSITIONS,
    TRAJECTORY,
    TRAJECTORY_VALID,
    WORLD_POSITIONS,
)
from ..planner import SEGMENT_ACTION, SEGMENT_SCENE, SEGMENT_WORLD, DiffusionPlanner, PlannerConfig
from ..pretrained import PreTrained
from .backbone import Backbone, _effective_weight, build_backbone
from .configuration import VLMConfig
from .persistence_prior import PersistencePrior, ShiftedPersistencePrior, current_codes
from .prompt import IGNORE_INDEX, PromptConfig, SequenceBuilder
from .motion_inputs import MOTION_SOURCES, MotionInputEmbedding
from .residual_inputs import ResidualInputEmbedding

PRIMARY_LOGITS = ("spatial", "full")
EGO_DIM = 5  # vx, vy, ax, ay, yaw rate (EgoKinematics.vector)
LEGACY_FORMAT = "tpsdrive.world_model/1"  # world_model.json's format before pretrained.py's
META_NAME = "world_model.json"
HEADS_NAME = "residual_heads.safetensors"
RESIDUAL_INPUTS_NAME = "residual_inputs.safetensors"
MOTION_INPUTS_NAME = "motion_inputs.safetensors"
PRIOR_NAME = "persistence_prior.safetensors"

# (the keys of the dict `TPSDriveModel.forward` returns are in tpsdrive.keys: OUT_LOSS, OUT_L_*)

__all__ = ["PRIMARY_LOGITS", "ResidualHeads", "TPSDriveModel", "WorldModelConfig"]


@dataclass(frozen=True)
class WorldModelConfig:
    """The Stage-2 model: backbone, prompt, residual heads, planner and loss weights.

    vlm: the backbone (VLMConfig; the tiny random Qwen3.5-VL by default).
    prompt: what the sequence holds (PromptConfig; TPS-Drive* = ego_status=True).
    planner: the diffusion planner; `cond_dim` must equal the backbone's hidden size (checked
        here for tiny backbones, at build time for checkpoints). Its `detach_condition` is
        overwritten by `detach_planner_condition` (one switch).
    num_codes: K, entries of the primary codebook V_1 (the `<bev_k>` tokens).
    num_cells: N = H' x W' primary codes per BEV map (25 x 25 = 625 in the paper and demo).
    num_residual_levels: L - 1, residual codebooks V_2..V_L (0: no residual heads).
    residual_codebook_size: K_l of every residual codebook.
        The four code sizes are the tokenizer's: left unset (0, and -1 for num_residual_levels) they are
        derived from it by `TPSDriveConfig` (config.py), so a preset never repeats them; a model is only
        built from a config whose sizes are resolved (`resolved`).
    residual_head_hidden: width of the hidden layer of each g_l (GELU MLP); 0 = a linear head.
    lambda_scene / lambda_world / lambda_plan / lambda_markers: weights of the total loss.
    lambda_res: weight of the residual CE inside L_world (Eq. 3).
    primary_logits: "spatial" (CE over the K <bev_k> logits) | "full" (whole vocabulary); see
        the module docstring.
    detach_planner_condition: stop L_plan's gradient at f_t (the paper); False = end to end.
    planner_ego_status: in the ego-status variant (prompt.ego_status, TPS-Drive*) the planner
        also reads the kinematics as a number (planner.ego_dim is set to 5 from these two;
        0 otherwise). False = they enter through the prompt text only. planner.prior (a residual
        to the kinematics' constant-velocity + yaw-rate rollout) is used by the ego-status
        variant only (PlannerConfig.prior).
    planner_command: the planner reads the navigation command as a learned embedding, one more
        memory token (sets planner.num_commands = len(COMMANDS); PlannerConfig.num_commands), in
        both variants: the command is an input the literature gives every planner. False = it
        reaches the planner only through the prompt's hidden states (the paper's form).
    planner_memory_layout: the planner's memory knows where each state comes from (sets
        planner.grid to the square cell grid of num_cells: world cells carry row / column
        embeddings, every token a world / scene / action / ego segment embedding; see
        PlannerConfig.grid). False = the paper's unordered set (planner.grid = (0, 0)).
    persistence_prior: False (the paper's form: the forecast's logits come from the LM head
        alone), or True: beta, a learned logit, is added to each cell's CURRENT code when its
        future code is predicted (persistence_prior.py), so copying the present is the easy
        default and the network learns the changes. beta starts from the training split's
        persistence rate (`fit_persistence_prior`). Used by the training CE, scheduled sampling,
        the decoder and Stage 3 alike; the residual heads get one beta_l per level at each
        cell's current level-l code (batch CURRENT_RESIDUAL_CODES). Saved as
        persistence_prior.safetensors.
    persistence_shifts: the row shifts whose current codes the primary level's prior copies
        (ShiftedPersistencePrior: ego-motion compensation without the ego speed; a square map).
        (0,) = the same cell only (PersistencePrior).
    persistence_gate: each shift's weight also depends on the state predicting the code (a linear
        map, zero-initialised), so the model picks the shift per sample.
    residual_inputs: B_t's residual codes enter the VLM's input: each current cell's input embedding
        gets + sum_l E_l[z(l)_n] (residual_inputs.py; zero-initialised tables, saved as
        residual_inputs.safetensors). False = the prompt holds the primary codes only (the paper's).
    motion_inputs: B_t's ego-motion planes enter the VLM's input unquantised: each current cell's input
        embedding gets + W m + b, m the planes' values (motion_inputs.py; zero-initialised, saved as
        motion_inputs.safetensors; batch CURRENT_MOTION). Needs bev.history.ego_motion; num_motion (the
        number of planes) is derived from the BEV's channels (config.py). False = the paper's token-only prompt.
    motion_source: what m is with motion_inputs (motion_inputs.py): "planes" (the BEV's ego-motion planes,
        the mean motion over each history window from past poses) or "can_bus" (the kinematics at t, what
        BEVFormer's can_bus vector adds to every BEV query; num_motion = 5, no history planes needed).
    scheduled_sampling: p in [0, 1), the probability that a world input token is the model's
        own teacher-forced argmax instead of the true code during training (module docstring);
        0 = plain teacher forcing.
    seed: seed of the residual heads' initialisation (the backbone has vlm.seed; the planner
        is seeded from this + 1).
    """

    vlm: VLMConfig = field(default_factory=VLMConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    planner: PlannerConfig = field(default_factory=lambda: PlannerConfig(cond_dim=256))
    num_codes: int = 0  # 0 / -1: follow the tokenizer (docstring)
    num_cells: int = 0
    num_residual_levels: int = -1
    residual_codebook_size: int = 0
    residual_head_hidden: int = 0
    lambda_scene: float = 1.0
    lambda_world: float = 1.0
    lambda_res: float = 1.0
    lambda_plan: float = 1.0
    lambda_markers: float = 1.0
    primary_logits: str = "spatial"
    detach_planner_condition: bool = True
    planner_ego_status: bool = True
    planner_command: bool = True
    planner_memory_layout: bool = True
    persistence_prior: bool = False
    persistence_shifts: tuple[int, ...] = (0,)
    persistence_gate: bool = False
    residual_inputs: bool = False
    motion_inputs: bool = False
    motion_source: str = "planes"
    num_motion: int = 0
    scheduled_sampling: float = 0.0
    seed: int = 0

    @property
    def resolved(self) -> bool:
        """The code sizes are set (not left to follow the tokenizer)."""
        return min(self.num_codes, self.num_cells, self.residual_codebook_size) > 0 and self.num_residual_levels >= 0

    def __post_init__(self) -> None:
        for name in ("num_codes", "num_cells", "residual_codebook_size"):
            if getattr(self, name) < 0:
                raise ValueError(f"WorldModelConfig: {name}={getattr(self, name)} must be >= 1 (0: the tokenizer's)")
        if self.num_residual_levels < -1:
            raise ValueError(f"WorldModelConfig: num_residual_levels={self.num_residual_levels} must be >= 0 "
                             "(-1: the tokenizer's L - 1)")
        if self.residual_head_hidden < 0:
            raise ValueError(f"WorldModelConfig: residual_head_hidden={self.residual_head_hidden} must be >= 0")
        for name in ("lambda_scene", "lambda_world", "lambda_res", "lambda_plan", "lambda_markers"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"WorldModelConfig: {name}={v} must be a finite number >= 0")
        object.__setattr__(self, "persistence_shifts", tuple(int(x) for x in self.persistence_shifts))
        if (self.persistence_shifts != (0,) or self.persistence_gate) and not self.persistence_prior:
            raise ValueError(f"WorldModelConfig: persistence_shifts={self.persistence_shifts} / persistence_gate="
                             f"{self.persistence_gate} need persistence_prior: true")
        # the checks against the cell grid wait until num_cells is resolved (0: it follows the tokenizer)
        side = math.isqrt(self.num_cells)
        if self.num_cells and (self.persistence_shifts != (0,) or self.persistence_gate) and side * side != self.num_cells:
            raise ValueError(f"WorldModelConfig: persistence_shifts need a square map, num_cells={self.num_cells}")
        if not self.persistence_shifts or len(set(self.persistence_shifts)) != len(self.persistence_shifts) or (
                min(self.persistence_shifts) < 0 or (self.num_cells and max(self.persistence_shifts) >= max(side, 1))):
            raise ValueError(f"WorldModelConfig: persistence_shifts={self.persistence_shifts} must be distinct rows "
                             f"in [0, {side})")
        if not (0.0 <= self.scheduled_sampling < 1.0):
            raise ValueError(f"WorldModelConfig: scheduled_sampling={self.scheduled_sampling} must be in [0, 1)")
        if self.motion_source not in MOTION_SOURCES:
            raise ValueError(f"WorldModelConfig: motion_source={self.motion_source!r} must be one of {MOTION_SOURCES}")
        if self.primary_logits not in PRIMARY_LOGITS:
            raise ValueError(f"WorldModelConfig: {self.primary_logits=} must be one of {PRIMARY_LOGITS}")
        if self.vlm.is_tiny and self.planner.cond_dim != self.vlm.tiny.hidden_size:
            raise ValueError(f"WorldModelConfig: planner.cond_dim={self.planner.cond_dim} must equal the backbone's "
                             f"hidden size vlm.tiny.hidden_size={self.vlm.tiny.hidden_size}")
        if self.planner.detach_condition != self.detach_planner_condition:
            object.__setattr__(self, "planner", dataclasses.replace(
                self.planner, detach_condition=self.detach_planner_condition))
        ego_dim = EGO_DIM if (self.prompt.ego_status and self.planner_ego_status) else 0
        grid = (0, 0)
        if self.planner_memory_layout and self.num_cells:
            side = math.isqrt(self.num_cells)
            if side * side != self.num_cells:
                raise ValueError(f"WorldModelConfig: planner_memory_layout needs a square cell grid, num_cells="
                                 f"{self.num_cells} is not a square (set planner_memory_layout: false)")
            grid = (side, side)
        derived = {"ego_dim": ego_dim, "grid": grid, "num_commands": len(COMMANDS) if self.planner_command else 0}
        if any(getattr(self.planner, k) != v for k, v in derived.items()):
            try:
                object.__setattr__(self, "planner", dataclasses.replace(self.planner, **derived))
            except ValueError as e:  # e.g. a prior that needs the ego status in the variant without it
                raise ValueError(f"WorldModelConfig: planner ({derived}): {e}") from None


class ResidualHeads(nn.Module):
    """The L-1 classification heads g_l, evaluated together: (..., D) -> (..., L-1, K_l) logits.

    Each level has its own weights (stacked, one einsum for all levels): linear, or
    Linear(D, hidden) -> GELU -> Linear(hidden, K_l) when `hidden` > 0.
    """

    def __init__(self, hidden_size: int, num_levels: int, codebook_size: int, hidden: int = 0) -> None:
        super().__init__()
        self.num_levels, self.codebook_size, self.hidden = num_levels, codebook_size, hidden
        d_in = hidden or hidden_size
        if hidden:
            self.w1 = nn.Parameter(_uniform((num_levels, hidden_size, hidden), hidden_size))  # (L-1, D, H)
            self.b1 = nn.Parameter(_uniform((num_levels, hidden), hidden_size))  # (L-1, H)
        self.w = nn.Parameter(_uniform((num_levels, d_in, codebook_size), d_in))  # (L-1, D|H, K_l)
        self.b = nn.Parameter(torch.zeros(num_levels, codebook_size))  # (L-1, K_l)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """(..., D) -> (..., L-1, K_l)."""
        if self.hidden:
            x = F.gelu(torch.einsum("...d,ldh->...lh", h, self.w1) + self.b1)  # (..., L-1, H)
            return torch.einsum("...lh,lhk->...lk", x, self.w) + self.b
        return torch.einsum("...d,ldk->...lk", h, self.w) + self.b


def _uniform(shape: tuple[int, ...], fan_in: int) -> torch.Tensor:
    bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default range
    return torch.empty(shape).uniform_(-bound, bound)


def _select(hidden: torch.Tensor, positions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """hidden (B, T, D), positions (B, S) -> (B, S, D) gathered states (padding rows zeroed under mask)."""
    idx = positions.clamp(0, hidden.shape[1] - 1).unsqueeze(-1).expand(-1, -1, hidden.shape[-1])
    out = hidden.gather(1, idx)  # (B, S, D)
    if mask is not None:
        out = out * mask.unsqueeze(-1).to(out.dtype)
    return out


class TPSDriveModel(PreTrained, nn.Module):
    """Backbone + residual heads g_l + diffusion planner; `forward(batch)` returns the Stage-2 losses.

    backbone / planner: pass pre-built parts (from_pretrained does); None builds them from the config.
    """

    def __init__(self, config: WorldModelConfig | None = None, backbone: Backbone | None = None,
                 planner: DiffusionPlanner | None = None) -> None:
        super().__init__()
        cfg = config or WorldModelConfig()
        if not cfg.resolved:
            raise ValueError(f"TPSDriveModel: the code sizes are unresolved (num_codes={cfg.num_codes}, num_cells="
                             f"{cfg.num_cells}, num_residual_levels={cfg.num_residual_levels}, residual_codebook_size="
                             f"{cfg.residual_codebook_size}): build the config through TPSDriveConfig, which derives "
                             "them from the tokenizer, or set them")
        self.config = cfg
        self.backbone = backbone if backbone is not None else build_backbone(cfg.vlm, num_codes=cfg.num_codes)
        vocab = self.backbone.vocab
        if vocab is None or vocab.num_codes != cfg.num_codes:
            raise ValueError(f"TPSDriveModel: the backbone holds {None if vocab is None else vocab.num_codes} spatial "
                             f"tokens, config.num_codes={cfg.num_codes}")
        d = self.backbone.hidden_size
        if cfg.planner.cond_dim != d:
            raise ValueError(f"TPSDriveModel: planner.cond_dim={cfg.planner.cond_dim} != backbone hidden size {d}")
        if getattr(self.backbone.hf_model.lm_head, "bias", None) is not None:
            raise ValueError("TPSDriveModel: LM heads with a bias are not supported (Qwen's have none)")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.residual_heads = ResidualHeads(d, cfg.num_residual_levels, cfg.residual_codebook_size,
                                                cfg.residual_head_hidden)
            if planner is None:
                torch.manual_seed(cfg.seed + 1)
                planner = DiffusionPlanner(cfg.planner)
        if planner.config != cfg.planner:
            raise ValueError(f"TPSDriveModel: planner config {planner.config} != config.planner {cfg.planner}")
        self.planner = planner
        self.persistence = None
        if cfg.persistence_prior:  # (the gate is zero-initialised: no draw from the global RNG)
            self.persistence = PersistencePrior() if cfg.persistence_shifts == (0,) and not cfg.persistence_gate else (
                ShiftedPersistencePrior((math.isqrt(cfg.num_cells),) * 2, cfg.persistence_shifts,
                                        d if cfg.persistence_gate else 0))
        self.residual_persistence = (PersistencePrior(levels=cfg.num_residual_levels)
                                     if cfg.persistence_prior and cfg.num_residual_levels else None)
        if cfg.residual_inputs and not cfg.num_residual_levels:
            raise ValueError("TPSDriveModel: residual_inputs=True needs residual levels (num_residual_levels=0)")
        self.residual_inputs = (ResidualInputEmbedding(cfg.num_residual_levels, cfg.residual_codebook_size, d)
                                if cfg.residual_inputs else None)  # zero-initialised: no draw from the RNG
        self.motion_inputs = MotionInputEmbedding(cfg.num_motion, d) if cfg.motion_inputs else None  # zero-initialised
        self.builder = SequenceBuilder.from_backbone(self.backbone, cfg.prompt, cfg.num_cells)
        self.backbone.spatial_grid = None
        if cfg.prompt.bev_positions == "grid":
            side = math.isqrt(cfg.num_cells)
            if side * side != cfg.num_cells:
                raise ValueError(f"TPSDriveModel: prompt.bev_positions='grid' needs a square map, num_cells="
                                 f"{cfg.num_cells} is not a square (set bev_positions: text)")
            self.backbone.spatial_grid = (side, side)

    # -- pieces shared with inference ---------------------------------------------------------

    @staticmethod
    def residual_source_positions(world_positions: torch.Tensor) -> torch.Tensor:
        """(B, N) positions whose input token is z(1)_n -> (B, N) positions the heads g_l read: the same.

        The state there has just seen cell n's primary code (the state one position earlier
        predicts that code). Written out as a function so the tests can check it.
        """
        return world_positions

    @property
    def action_ids(self) -> list[int]:
        """The action span's token ids: `<action>` and the action prompt (teacher-forced, A of them)."""
        action = [self.builder.action]
        if self.config.prompt.action_prompt:
            action += list(self.builder.tokenizer(self.config.prompt.action_prompt, add_special_tokens=False)[INPUT_IDS])
        return action

    def decoder(self):
        """The constrained decoder of this model's sequence (N world codes, the action prompt teacher-forced)."""
        from .decoding import ConstrainedDecoder

        return ConstrainedDecoder(self.backbone, num_world_tokens=self.config.num_cells, action_ids=self.action_ids,
                                  persistence=self.persistence, residual_inputs=self.residual_inputs,
                                  motion_inputs=self.motion_inputs, template=self.builder.template)

    def input_offsets(self, input_ids: torch.Tensor, current_residual: torch.Tensor | None,
                      current_motion: torch.Tensor | None = None) -> torch.Tensor | None:
        """(B, T) ids holding the current map, (B, L-1, N) its residual codes, (B, n_motion) its ego-motion values
        -> (B, T, D) offsets to the input embeddings (residual_inputs.py + motion_inputs.py), or None when the
        model has neither."""
        parts = []
        if self.residual_inputs is not None:
            if current_residual is None:
                raise KeyError(f"residual_inputs=True: the prompt's residual codes are needed; pass batch["
                               f"{CURRENT_RESIDUAL_CODES!r}] ({input_ids.shape[0]}, {self.config.num_residual_levels}, "
                               f"{self.config.num_cells})")
            parts.append(self.residual_inputs(input_ids, current_residual, self.backbone.vocab))
        if self.motion_inputs is not None:
            if current_motion is None:
                raise KeyError(f"motion_inputs=True: B_t's ego-motion values are needed; pass batch["
                               f"{CURRENT_MOTION!r}] ({input_ids.shape[0]}, {self.config.num_motion})")
            if current_motion.shape[-1] != self.config.num_motion:  # the planes given to a "can_bus" model, or back
                raise ValueError(f"motion_source={self.config.motion_source!r} takes {self.config.num_motion} motion "
                                 f"values per sample, got {current_motion.shape[-1]}: pass SFT samples through "
                                 f"with_motion_source(samples, {self.config.motion_source!r}) (vlm/motion_inputs.py)")
            parts.append(self.motion_inputs(input_ids, current_motion, self.backbone.vocab, self.config.num_cells))
        return sum(parts[1:], parts[0]) if parts else None

    def condition_segments(self, cond_mask: torch.Tensor) -> torch.Tensor:
        """(B, S) mask of f_t = [world (N), scene (S_b), action (A)] -> (B, S) SEGMENT_* ids.

        The first N rows are the world cells, the last A real rows of each row the action span,
        the real rows in between the scene span; padding (anywhere: at the end of packed SFT
        rows, inside the scene span of decoded ones) reads SEGMENT_SCENE and is masked anyway.
        """
        n, a = self.config.num_cells, len(self.action_ids)
        real = cond_mask.bool()
        after = real.long().flip(1).cumsum(1).flip(1)  # (B, S) real rows at or after each position
        seg = torch.full(cond_mask.shape, SEGMENT_SCENE, dtype=torch.long, device=cond_mask.device)
        seg[real & (after <= a)] = SEGMENT_ACTION
        seg[:, :n] = SEGMENT_WORLD
        return seg

    def planner_inputs(self, batch: dict, cond_mask: torch.Tensor) -> dict[str, torch.Tensor | None]:
        """The planner's keyword inputs besides f_t, from a prompt batch (prompt.py's keys):
        {"ego": EGO_STATUS (B, 5) or None, "command": COMMAND (B,) or None, "segments": (B, S) or None},
        each present exactly when the planner reads it (planner.ego_dim, num_commands, grid)."""
        pc = self.config.planner
        out: dict[str, torch.Tensor | None] = {PLANNER_EGO: None, COMMAND: None,
                                               PLANNER_SEGMENTS: self.condition_segments(cond_mask)}
        for name, key, needed in ((PLANNER_EGO, EGO_STATUS, pc.ego_dim), (COMMAND, COMMAND, pc.num_commands)):
            if needed:
                if batch.get(key) is None:
                    raise KeyError(f"batch[{key!r}] is required: the planner reads it (planner.{name} input)")
                out[name] = batch[key]
        return out

    def lm_head_weight(self) -> torch.Tensor:
        """(V, D) effective LM head matrix (trained new-token rows swapped in; differentiable in them)."""
        return _effective_weight(self.backbone.hf_model.lm_head)

    def residual_logits(self, hidden: torch.Tensor, world_positions: torch.Tensor,
                        current_residual: torch.Tensor | None = None) -> torch.Tensor:
        """hidden (B, T, D), world_positions (B, N) -> (B, N, L-1, K_l) logits of g_l (the residual
        persistence prior added at current_residual (B, L-1, N), B_t's residual codes, when the model has one)."""
        h = _select(hidden, self.residual_source_positions(world_positions))  # (B, N, D)
        return self.residual_code_logits(h, current_residual)

    def residual_code_logits(self, h: torch.Tensor, current_residual: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, D) states AT each z(1)_n -> (B, N, L-1, K_l) logits of g_l, + beta_l at each cell's current
        level-l code with the residual persistence prior (current_residual (B, L-1, N) then required)."""
        logits = self.residual_heads(h)
        if self.residual_persistence is None:
            return logits
        if current_residual is None:
            raise KeyError(f"the residual persistence prior needs B_t's residual codes: pass batch[{CURRENT_RESIDUAL_CODES!r}]"
                           f" ({h.shape[0]}, {self.config.num_residual_levels}, {h.shape[1]})")
        want = (h.shape[0], self.config.num_residual_levels, h.shape[1])
        if tuple(current_residual.shape) != want:
            raise ValueError(f"current residual codes must be {want}, got {tuple(current_residual.shape)}")
        return self.residual_persistence(logits, current_residual.to(h.device).long().transpose(1, 2))

    def planner_condition(self, hidden: torch.Tensor, cond_positions: torch.Tensor,
                          cond_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """f_t: hidden (B, T, D) at cond_positions (B, S) -> ((B, S, D), (B, S) bool); detached per config."""
        cond = _select(hidden, cond_positions, cond_mask)  # (B, S, D)
        if self.config.detach_planner_condition:
            cond = cond.detach()
        return cond, cond_mask.bool()

    def fit_planner_normalizer(self, trajectories: torch.Tensor, kinematics: torch.Tensor | None = None,
                               command: torch.Tensor | None = None, valid: torch.Tensor | None = None) -> TPSDriveModel:
        """Fit the planner's trajectory normaliser on (M, 8, 3) training trajectories (and, when the
        planner reads the ego status, its ego standardisation on their (M, 5) kinematics and its
        learned prior on the kinematics, the (M,) commands and the (M, 8) valid poses); returns self."""
        pc = self.config.planner
        ego = torch.as_tensor(kinematics).float() if kinematics is not None and pc.ego_dim else None
        command = torch.as_tensor(command).long() if command is not None and pc.num_commands else None
        self.planner.fit_normalizer(torch.as_tensor(trajectories).float(), ego=ego, command=command,
                                    valid=None if valid is None else torch.as_tensor(valid).bool())
        return self

    def fit_persistence_prior(self, current: torch.Tensor, future: torch.Tensor,
                              current_residual: torch.Tensor | None = None,
                              future_residual: torch.Tensor | None = None) -> TPSDriveModel:
        """Start beta from (M, N) current and future primary codes of the training split, and beta_l
        from (M, L-1, N) current and future residual codes (PersistencePrior.fit); a no-op without
        the prior. Returns self."""
        if self.persistence is not None:
            self.persistence.fit(torch.as_tensor(current), torch.as_tensor(future), self.config.num_codes)
        if self.residual_persistence is not None:
            if current_residual is None or future_residual is None:
                raise ValueError("fit_persistence_prior: the residual prior needs the current and future residual codes")
            self.residual_persistence.fit(torch.as_tensor(current_residual), torch.as_tensor(future_residual),
                                          self.config.residual_codebook_size)
        return self

    # -- losses -------------------------------------------------------------------------------

    @torch.no_grad()
    def world_argmax(self, batch: dict[str, torch.Tensor], input_ids: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N) teacher-forced argmax codes (0..K-1) of the future primary codes given the inputs
        (default batch[INPUT_IDS]); each from the state one position before the code."""
        ids = batch[INPUT_IDS] if input_ids is None else input_ids
        hidden = self.backbone(input_ids=ids, attention_mask=batch[ATTENTION_MASK], pixel_values=batch.get(PIXEL_VALUES),
                               image_grid_thw=batch.get(IMAGE_GRID_THW), compute_logits=False,
                               input_offsets=self.input_offsets(ids, batch.get(CURRENT_RESIDUAL_CODES), batch.get(CURRENT_MOTION))).hidden_states
        return self.world_code_logits(_select(hidden, batch[WORLD_POSITIONS] - 1), ids).argmax(-1)  # (B, N)

    def world_code_logits(self, h_pred: torch.Tensor, input_ids: torch.Tensor, full_vocab: bool = False) -> torch.Tensor:
        """(B, N, D) states one position before each z(1)_n, (B, T) ids holding the prompt's current map
        -> (B, N, K) logits over the K primary codes ((B, N, V) over the vocabulary with full_vocab),
        the persistence prior's beta added at each cell's current code when the model has one."""
        vocab = self.backbone.vocab
        head = self.lm_head_weight()
        logits = h_pred @ (head if full_vocab else head[vocab.bev_start:vocab.bev_end]).to(h_pred.dtype).t()
        if self.persistence is None:
            return logits
        src, ok = self.persistence.sources(current_codes(input_ids, vocab, h_pred.shape[1]))  # (B, N, S) x 2
        return self.persistence.add(logits, src + vocab.bev_start if full_vocab else src, ok, hidden=h_pred)

    @torch.no_grad()
    def feed_own_predictions(self, batch: dict[str, torch.Tensor], prob: float,
                             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Scheduled sampling's inputs (module docstring): -> (input_ids (B, T) with world codes replaced, (B, N) bool fed).

        fed[b, n] is True where the input token at world_positions[b, n] is now the model's
        argmax <bev_k> given the true previous cells (it may equal the true code).
        """
        world = batch[WORLD_POSITIONS]  # (B, N)
        predicted = self.world_argmax(batch) + self.backbone.vocab.bev_start  # (B, N) token ids, always a <bev_k>
        u = torch.rand(world.shape, generator=generator, device=world.device if generator is None else generator.device)
        fed = u.to(world.device) < prob
        input_ids = batch[INPUT_IDS].clone()
        input_ids.scatter_(1, world, torch.where(fed, predicted, input_ids.gather(1, world)))
        return input_ids, fed

    def _next_token_ce(self, hidden: torch.Tensor, labels: torch.Tensor, positions: torch.Tensor,
                       mask: torch.Tensor, head: torch.Tensor) -> torch.Tensor:
        """Mean CE of labels at (B, S) positions (under mask), predicted from the state one position earlier."""
        b_idx, s_idx = mask.bool().nonzero(as_tuple=True)
        if b_idx.numel() == 0:
            return hidden.new_zeros(())
        pos = positions[b_idx, s_idx]  # (M,)
        if int(pos.min()) < 1:
            raise ValueError("a supervised position is 0: nothing precedes it to predict it")
        target = labels[b_idx, pos]  # (M,)
        if bool((target == IGNORE_INDEX).any()):
            raise ValueError("labels are -100 at supervised positions: the batch's index tensors and labels disagree")
        logits = hidden[b_idx, pos - 1] @ head.t()  # (M, V)
        return F.cross_entropy(logits.float(), target)

    def forward(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None, timesteps: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Stage-2 losses of a collated batch (keys of prompt.py); see the module docstring.

        generator / noise (B, 8, 4) / timesteps (B,): the planner's diffusion randomness (drawn
        when None). RESIDUAL_CODES (B, L-1, N) is required when there are residual levels and
        TRAJECTORY (B, 8, 3) when lambda_plan > 0.
        """
        cfg = self.config
        vocab = self.backbone.vocab
        input_ids, labels = batch[INPUT_IDS], batch[LABELS]  # (B, T)
        fed = None  # (B, N) world inputs replaced by the model's own codes (scheduled sampling)
        if self.training and cfg.scheduled_sampling > 0 and batch[WORLD_POSITIONS].shape[1]:
            input_ids, fed = self.feed_own_predictions(batch, cfg.scheduled_sampling)
        out = self.backbone(input_ids=input_ids, attention_mask=batch[ATTENTION_MASK],
                            pixel_values=batch.get(PIXEL_VALUES), image_grid_thw=batch.get(IMAGE_GRID_THW),
                            compute_logits=False,
                            input_offsets=self.input_offsets(input_ids, batch.get(CURRENT_RESIDUAL_CODES), batch.get(CURRENT_MOTION)))
        hidden = out.hidden_states  # (B, T, D)
        head = self.lm_head_weight()  # (V, D)

        l_scene = self._next_token_ce(hidden, labels, batch[SCENE_POSITIONS], batch[SCENE_MASK], head)
        l_markers = self._next_token_ce(hidden, labels, batch[MARKER_POSITIONS], batch[MARKER_MASK], head)

        # L_world, autoregressive primary: the state at p - 1 predicts z(1)_n at p.
        world = batch[WORLD_POSITIONS]  # (B, N)
        b, n = world.shape
        target_ids = labels.gather(1, world)  # (B, N)
        if n and not bool(vocab.is_bev(target_ids).all()):
            raise ValueError("labels at world_positions are not <bev_*> ids: the batch's indices and labels disagree")
        h_pred = _select(hidden, world - 1)  # (B, N, D)
        full = cfg.primary_logits != "spatial"
        logits = self.world_code_logits(h_pred, batch[INPUT_IDS], full_vocab=full)  # (B, N, K) or (B, N, V)
        target = target_ids if full else target_ids - vocab.bev_start
        l_primary = F.cross_entropy(logits.reshape(b * n, -1).float(), target.reshape(-1)) if n else hidden.new_zeros(())

        # L_world, parallel residual: g_l read the state AT z(1)_n.
        levels = cfg.num_residual_levels
        l_residual = hidden.new_zeros(())
        if levels and n:
            if RESIDUAL_CODES not in batch:
                raise KeyError(f"batch[{RESIDUAL_CODES!r}] (B, {levels}, N) is required with num_residual_levels={levels}")
            res = batch[RESIDUAL_CODES].to(hidden.device)  # (B, L-1, N)
            if tuple(res.shape) != (b, levels, n):
                raise ValueError(f"batch[{RESIDUAL_CODES!r}] must be ({b}, {levels}, {n}), got {tuple(res.shape)}")
            if int(res.min()) < 0 or int(res.max()) >= cfg.residual_codebook_size:
                raise ValueError(f"residual codes span [{int(res.min())}, {int(res.max())}], outside "
                                 f"[0, {cfg.residual_codebook_size})")
            res_logits = self.residual_logits(hidden, world, batch.get(CURRENT_RESIDUAL_CODES))  # (B, N, L-1, K_l)
            per_level = F.cross_entropy(res_logits.permute(0, 3, 2, 1).float(), res, reduction="none")  # (B, L-1, N)
            cells = per_level.permute(0, 2, 1)  # (B, N, L-1)
            kept = cells if fed is None else cells[~fed]  # scheduled sampling: the cells fed their true code
            l_residual = kept.reshape(-1, levels).mean(0).sum()  # mean over cells, sum over levels
        l_world = l_primary + cfg.lambda_res * l_residual

        # L_plan on f_t = [h_world, h_scene, h_action].
        l_plan = hidden.new_zeros(())
        if cfg.lambda_plan > 0 or TRAJECTORY in batch:
            if TRAJECTORY not in batch:
                raise KeyError(f"batch[{TRAJECTORY!r}] (B, 8, 3) is required with lambda_plan={cfg.lambda_plan}")
            cond, cond_mask = self.planner_condition(hidden, batch[COND_POSITIONS], batch[COND_MASK])
            l_plan = self.planner(cond, cond_mask, batch[TRAJECTORY], noise=noise, timesteps=timesteps,
                                  generator=generator, valid=batch.get(TRAJECTORY_VALID),
                                  **self.planner_inputs(batch, cond_mask))[OUT_LOSS]

        loss = (cfg.lambda_scene * l_scene + cfg.lambda_world * l_world + cfg.lambda_plan * l_plan
                + cfg.lambda_markers * l_markers)
        return {OUT_LOSS: loss, OUT_L_SCENE: l_scene, OUT_L_WORLD: l_world, OUT_L_WORLD_PRIMARY: l_primary,
                OUT_L_WORLD_RESIDUAL: l_residual, OUT_L_PLAN: l_plan, OUT_L_MARKERS: l_markers}

    # -- persistence --------------------------------------------------------------------------

    # PreTrained (pretrained.py), atomic: <dir>.tmp renamed into place:
    #     world_model.json               {"format", "class", "config": WorldModelConfig}
    #     backbone/                      Backbone.save_pretrained (adapter, tokenizer, tiny base)
    #     residual_heads.safetensors     g_l weights
    #     persistence_prior.safetensors  beta (and beta_l of the residual levels) of the persistence prior
    #     residual_inputs.safetensors    E_2..E_L of the current map's residual codes (residual_inputs=True)
    #     motion_inputs.safetensors      W, b of the current map's ego-motion values (motion_inputs=True)
    #     planner/                       DiffusionPlanner.save_pretrained (weights + normaliser + config)
    config_class = WorldModelConfig
    meta_name = META_NAME
    legacy_formats = (LEGACY_FORMAT,)

    def pretrained_state(self) -> None:
        return None  # every part has its own file (above)

    def save_parts(self, directory: Path) -> None:
        self.backbone.save_pretrained(directory / "backbone")
        write_safetensors({k: v.detach().cpu().contiguous() for k, v in self.residual_heads.state_dict().items()},
                          directory / HEADS_NAME)
        self.planner.save_pretrained(directory / "planner")
        if self.residual_inputs is not None:
            write_safetensors({k: v.detach().cpu().contiguous() for k, v in self.residual_inputs.state_dict().items()},
                              directory / RESIDUAL_INPUTS_NAME)
        if self.motion_inputs is not None:
            write_safetensors({k: v.detach().cpu().contiguous() for k, v in self.motion_inputs.state_dict().items()},
                              directory / MOTION_INPUTS_NAME)
        if self.persistence is not None:
            tensors = {f"primary_{k}" if k != "beta" else k: v.detach().cpu().reshape(-1 if k == "beta" else v.shape)
                       .contiguous() for k, v in self.persistence.state_dict().items()}
            if self.residual_persistence is not None:
                tensors["residual_beta"] = self.residual_persistence.beta.detach().cpu().contiguous()
            write_safetensors(tensors, directory / PRIOR_NAME)

    @classmethod
    def from_pretrained(cls, directory: str | Path, trainable: bool = False,
                        pretrained_path: str | None = None) -> TPSDriveModel:
        """Rebuild a saved model; `trainable` keeps every trained part trainable (else eval mode, all frozen);
        `pretrained_path` relocates the backbone's checkpoint."""
        return super().from_pretrained(directory, trainable=trainable, pretrained_path=pretrained_path)

    @classmethod
    def from_config(cls, cfg: WorldModelConfig, meta: dict, directory: Path, trainable: bool = False,
                    pretrained_path: str | None = None) -> TPSDriveModel:
        if pretrained_path is not None:
            cfg = dataclasses.replace(cfg, vlm=dataclasses.replace(cfg.vlm, pretrained_path=pretrained_path))
        backbone = Backbone.from_pretrained(directory / "backbone", trainable=trainable, pretrained_path=pretrained_path)
        planner = DiffusionPlanner.from_pretrained(directory / "planner")
        return cls(cfg, backbone=backbone, planner=planner)

    def load_parts(self, directory: Path, meta: dict, trainable: bool = False, pretrained_path: str | None = None) -> None:
        self.residual_heads.load_state_dict(read_safetensors(directory / HEADS_NAME))
        if self.residual_inputs is not None:
            if not (directory / RESIDUAL_INPUTS_NAME).is_file():
                raise FileNotFoundError(f"{directory}: config.residual_inputs=True but no {RESIDUAL_INPUTS_NAME}")
            self.residual_inputs.load_state_dict(read_safetensors(directory / RESIDUAL_INPUTS_NAME))
        if self.motion_inputs is not None:
            if not (directory / MOTION_INPUTS_NAME).is_file():
                raise FileNotFoundError(f"{directory}: config.motion_inputs=True but no {MOTION_INPUTS_NAME}")
            self.motion_inputs.load_state_dict(read_safetensors(directory / MOTION_INPUTS_NAME))
        if self.persistence is not None:
            if not (directory / PRIOR_NAME).is_file():
                raise FileNotFoundError(f"{directory}: config.persistence_prior={self.config.persistence_prior} but no "
                                        f"{PRIOR_NAME}")
            saved = read_safetensors(directory / PRIOR_NAME)
            with torch.no_grad():
                self.persistence.beta.copy_(saved["beta"].reshape(self.persistence.beta.shape))
                if getattr(self.persistence, "gate", None) is not None:
                    self.persistence.gate.load_state_dict({k: saved[f"primary_gate.{k}"] for k in ("weight", "bias")})
                if self.residual_persistence is not None:
                    self.residual_persistence.beta.copy_(saved["residual_beta"])
        if trainable:
            self.train()
        else:
            self.residual_heads.requires_grad_(False)
            for prior in (self.persistence, self.residual_persistence, self.residual_inputs, self.motion_inputs):
                if prior is not None:
                    prior.requires_grad_(False)
            self.planner.requires_grad_(False)
            self.eval()
