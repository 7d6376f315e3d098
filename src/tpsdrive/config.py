"""The composition root: `TPSDriveConfig`, the whole project's typed configuration, and its stage sections.

    cfg = load_config("configs/demo.yaml", overrides=["data.n_scenes=4"])

Dataclasses are the single source of truth; YAML presets override them. The I/O (YAML, `base:` chains,
`build` / `to_dict`, the one-line errors) lives on the floor in configio.py, so that the layers below
this module can read and write their own configs without importing it.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
from dataclasses import dataclass, field
from pathlib import Path

from . import configio
from .constants import STAGE2_VARIANTS  # re-exported: the one definition is in constants.py (the CLI reads it)
from .data.bev import BEVGridConfig, ego_motion_channels
from .data.bev_camera import CameraBEVConfig
from .data.configuration import BEVConfig, DataConfig  # re-exported: sections of TPSDriveConfig
from .data.world.generate import WorldConfig
from .configio import build, to_dict  # re-exported for the layers above (training, experiments, cli)
from .errors import ConfigError  # re-exported: the one definition is in errors.py (imported by the CLI alone)
from .perception.centerpoint import CenterPointConfig
from .rl.rewards import RewardConfig
from .tokenizer.configuration import TokenizerConfig
from .training.configuration import PlannerFitConfig, TrainConfig
from .vlm.model import EGO_DIM, WorldModelConfig


@dataclass(frozen=True)
class Stage1Config:
    """Task-guidance weights of the tokenizer's phase primary: λh (heatmap) and λb (box) of the frozen head."""

    heatmap_weight: float = 1.0
    box_weight: float = 1.0
    # L_rec's weight of each BEV channel, by name or fnmatch pattern (first match wins, unnamed channels 1);
    # {} = the plain channel mean. Resolved into tokenizer.channel_weights against bev.channel_names.
    rec_channel_weights: dict[str, float] = field(default_factory=dict)
    # L_rec's extra per-cell weight where a channel (name / pattern, unnamed 0) is > 0.5: tokenizer.cell_focus
    rec_cell_focus: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.heatmap_weight < 0 or self.box_weight < 0:
            raise ValueError(f"{self.heatmap_weight=} and {self.box_weight=} must be >= 0")
        bad = {k: v for k, v in {**self.rec_channel_weights, **self.rec_cell_focus}.items()
               if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, (int, float))
               or not math.isfinite(v) or v < 0}
        if bad:
            raise ValueError(f"rec_channel_weights / rec_cell_focus {bad} must map channel names / patterns to "
                             f"finite numbers >= 0")

    def channel_weights(self, names: tuple[str, ...], field_name: str = "rec_channel_weights") -> tuple[float, ...]:
        """Per-channel values of `names` from `field_name`'s rules (() without any rule; unnamed channels get 1
        for rec_channel_weights, 0 for rec_cell_focus); a rule matching no channel is an error."""
        rules = getattr(self, field_name)
        if not rules:
            return ()
        unused = [p for p in rules if not any(fnmatch.fnmatchcase(n, p) for n in names)]
        if unused:
            raise ValueError(f"stage1.{field_name}: {unused} match none of the BEV channels {list(names)}")
        default = 1.0 if field_name == "rec_channel_weights" else 0.0
        return tuple(float(next((w for p, w in rules.items() if fnmatch.fnmatchcase(n, p)), default)) for n in names)



@dataclass(frozen=True)
class Stage2Config(TrainConfig):
    """Stage 2, supervised fine-tuning of the world model and planner (L_scene + L_world + L_plan).

    The loop's fields are TrainConfig's: steps, batch_size (the GLOBAL batch, over processes and
    micro-batches), grad_accum_steps, lr, weight_decay, warmup_steps, grad_clip,
    mixed_precision ("auto": bf16 on a CUDA device that has it, else "fp32"), log_every,
    save_every (checkpoint every n steps), seed (data order and per-step randomness).
    model: the TPS-Drive model (backbone, prompt, residual heads, planner, loss weights). Its
        code sizes (num_codes, num_cells, num_residual_levels, residual_codebook_size) must
        equal the Stage-1 tokenizer's (K_1, H' x W', L - 1, K_l); checked when training starts.
    encode_batch_size: BEV maps per tokenizer forward while the codes are precomputed.
    variants: which models `tpsdrive demo` trains from this section: "tps_drive" (no ego
        status) and / or "tps_drive_ego" (TPS-Drive*: `model.prompt.ego_status` switched on).
    variant_model: per variant, the `model` keys it sets differently (nested as in `model`), e.g.
        `{tps_drive: {motion_inputs: true, motion_source: can_bus, planner: {prior: condition}}}`:
        applied by `variant_config` on top of `model` (the derived sizes are derived again), so the
        two variants of one run can differ in more than the ego status. Empty: both are `model`.
    planner_fit: None (the planner trains only beside the SFT steps), or the detached planner's
        own schedule after them, on cached conditions (training/planner_fit.py).
    """

    steps: int = 300
    batch_size: int = 4
    lr: float = 2e-4
    mixed_precision: str = "auto"
    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    encode_batch_size: int = 16
    variants: tuple[str, ...] = STAGE2_VARIANTS
    variant_model: dict = field(default_factory=dict, hash=False)
    planner_fit: PlannerFitConfig | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encode_batch_size < 1:
            raise ValueError(f"{self.encode_batch_size=} must be >= 1")
        object.__setattr__(self, "variants", tuple(self.variants))
        bad = [v for v in self.variants if v not in STAGE2_VARIANTS]
        if bad or not self.variants or len(set(self.variants)) != len(self.variants):
            raise ValueError(f"stage2.variants={list(self.variants)}: expected a non-empty subset of {list(STAGE2_VARIANTS)}")
        unknown = sorted(set(self.variant_model) - set(STAGE2_VARIANTS))
        if unknown or not all(isinstance(v, dict) for v in self.variant_model.values()):
            raise ValueError(f"stage2.variant_model: expected {{variant: {{model key: value}}}} with variants in "
                             f"{list(STAGE2_VARIANTS)}, got {self.variant_model!r}")
        # a bad key or value of a variant fails in variant_model_config, naming the variant
        models = {"stage2.model": self.model,
                  **{f"stage2.variant_model.{v}": self.variant_model_config(v) for v in self.variant_model}}
        for where, model in models.items():
            if model.planner.prior == "condition" and self.planner_fit is None:
                raise ValueError(f"{where}: planner.prior='condition' is fitted on the planner fit's cached conditions "
                                 "and needs stage2.planner_fit: set stage2.planner_fit (training/planner_fit.py)")

    def variant_model_config(self, variant: str) -> WorldModelConfig:
        """`model` with `variant_model[variant]` applied (the motion count and the planner's derived fields reset,
        so they follow the variant's settings); `model` itself for a variant without overrides."""
        override = self.variant_model.get(variant)
        if not override:
            return self.model
        tree = to_dict(self.model)
        tree["num_motion"] = 0  # derived again from the variant's motion source (TPSDriveConfig)
        for k in ("ego_dim", "grid", "num_commands"):  # derived again by WorldModelConfig
            tree["planner"].pop(k, None)
        return build(WorldModelConfig, configio.deep_merge(tree, override), f"stage2.variant_model.{variant}")


SCHEDULERS = ("ddim", "ddpm")


@dataclass(frozen=True)
class Stage3Config(TrainConfig):
    """Stage 3, reward-driven refinement (GRPO over world tokens, reward-weighted denoising for the planner).

    TrainConfig's fields: `steps` counts optimizer steps = rounds x inner_epochs; `batch_size`
    is the prompts per round (global; each gets `group_size` rollouts); `save_every` must be a
    multiple of inner_epochs (checkpoints fall between rounds, so a resume regenerates the same
    rollouts); grad_accum_steps must be 1.
    group_size: G rollouts per prompt (>= 2: advantages are relative within the group).
    inner_epochs: mu, optimizer steps over one batch of rollouts (>= 2 by default, so the
        clipped ratio acts).
    clip_eps: epsilon of the clipped importance ratio.
    kl_weight: weight of the k3 KL of the world tokens to the frozen Stage-2 reference.
    temperature / top_p / max_scene_tokens: the rollouts' constrained sampling (DecodingConfig).
    planner_scheduler / planner_eta: stochastic trajectory sampling: "ddim" with eta > 0, or "ddpm".
    planner_beta: beta of the planner's reward weights w = G softmax(A / beta) within a group.
    bc_weight: weight of the plain denoising loss on the GT trajectory (behaviour cloning
        toward the Stage-2 data: the guard against reward hacking of the planner).
    world_weight / plan_weight: weights of the two branches in the total loss.
    max_prompts: train on a fixed random subset of this many prompts (seeded by `seed`; 0 = all):
        with max_prompts = batch_size every round sees the same prompts, so the rollouts' reward
        across rounds shows whether the objective improves the policy where it is trained.
    reward: the offline reward's terms and weights (rl/rewards.py; the optional collision /
        drivable / pdm terms read the keyframe's PDM scene, rl/scene_rewards.py).
    in_demo: whether `tpsdrive demo` runs this stage on its first Stage-2 variant (and scores it);
        False skips it there (configs/learn.yaml: its question is Stage 2's, Table 4 measures Stage 3).
    """

    steps: int = 20
    batch_size: int = 2
    lr: float = 1e-4
    save_every: int = 10
    log_every: int = 2
    group_size: int = 4
    inner_epochs: int = 2
    clip_eps: float = 0.2
    kl_weight: float = 0.05
    temperature: float = 1.0
    top_p: float = 1.0
    max_scene_tokens: int = 160
    planner_scheduler: str = "ddim"
    planner_eta: float = 1.0
    planner_beta: float = 1.0
    bc_weight: float = 0.5
    world_weight: float = 1.0
    plan_weight: float = 1.0
    max_prompts: int = 0
    reward: RewardConfig = field(default_factory=RewardConfig)
    in_demo: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.group_size < 2:
            raise ValueError(f"stage3.group_size={self.group_size} must be >= 2 (advantages are relative within a group)")
        if self.inner_epochs < 1:
            raise ValueError(f"stage3.inner_epochs={self.inner_epochs} must be >= 1")
        if self.steps % self.inner_epochs or (self.save_every and self.save_every % self.inner_epochs):
            raise ValueError(f"stage3.steps={self.steps} and save_every={self.save_every} must be multiples of "
                             f"inner_epochs={self.inner_epochs}")
        if self.grad_accum_steps != 1:
            raise ValueError(f"stage3.grad_accum_steps={self.grad_accum_steps}: Stage 3 supports 1 only")
        if self.max_prompts < 0:
            raise ValueError(f"stage3.max_prompts={self.max_prompts} must be >= 0 (0 = every prompt)")
        for name in ("clip_eps", "planner_beta", "temperature"):
            if not getattr(self, name) > 0:
                raise ValueError(f"stage3.{name}={getattr(self, name)} must be > 0")
        for name in ("kl_weight", "bc_weight", "world_weight", "plan_weight"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"stage3.{name}={getattr(self, name)} must be a finite number >= 0")
        if self.planner_scheduler not in SCHEDULERS:
            raise ValueError(f"stage3.planner_scheduler={self.planner_scheduler!r} must be one of {SCHEDULERS}")
        if not 0.0 < self.planner_eta <= 1.0 and self.planner_scheduler == "ddim":
            raise ValueError(f"stage3.planner_eta={self.planner_eta} must be in (0, 1] (stochastic DDIM)")


@dataclass(frozen=True)
class TPSDriveConfig:
    """The whole project's configuration."""

    data: DataConfig = field(default_factory=DataConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    bev: BEVConfig = field(default_factory=BEVConfig)
    # the camera BEV encoder (bev.source: camera) and its training (`tpsdrive train bev`); grid follows bev
    camera_bev: CameraBEVConfig = field(default_factory=CameraBEVConfig)
    stage_bev: TrainConfig = field(default_factory=lambda: TrainConfig(steps=600, batch_size=4, lr=2e-3))
    detector: CenterPointConfig = field(default_factory=CenterPointConfig)  # grid, in_channels follow bev
    stage0: TrainConfig = field(default_factory=lambda: TrainConfig(steps=300, batch_size=8, lr=2e-3))
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)  # input_size, in_channels follow bev
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage1_primary: TrainConfig = field(default_factory=lambda: TrainConfig(steps=400, batch_size=8, lr=2e-3))
    stage1_residual: TrainConfig = field(default_factory=lambda: TrainConfig(steps=200, batch_size=8, lr=2e-3))
    # fine-tuning a copy of the frozen head on a tokenizer's decoded features (the ablation's fair comparison)
    head_finetune: TrainConfig = field(default_factory=lambda: TrainConfig(steps=150, batch_size=8, lr=1e-3))
    stage2: Stage2Config = field(default_factory=Stage2Config)
    stage3: Stage3Config = field(default_factory=Stage3Config)
    # One run seed: when set, every training seed is set from it once (`_apply_run_seed`), and the field reads
    # None again, so a later replace of one section's seed is kept. The world's seed (data.seed) is the data's.
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.seed is not None:
            self._apply_run_seed(self.seed)
            object.__setattr__(self, "seed", None)
        # One BEV grid: the detector reads bev.grid (a detector.grid of its own must agree).
        if self.detector.grid != self.bev.grid:
            if self.detector.grid != BEVGridConfig():
                raise ValueError(f"detector.grid={self.detector.grid} differs from bev.grid={self.bev.grid}; set bev.grid only")
            object.__setattr__(self, "detector", dataclasses.replace(self.detector, grid=self.bev.grid))
        if self.camera_bev.grid != self.bev.grid:
            if self.camera_bev.grid != BEVGridConfig():
                raise ValueError(f"camera_bev.grid={self.camera_bev.grid} differs from bev.grid={self.bev.grid}; set bev.grid only")
            object.__setattr__(self, "camera_bev", dataclasses.replace(self.camera_bev, grid=self.bev.grid))
        if self.bev.source == "camera" and self.bev.camera_dir:
            self._check_camera_encoder()
        shape = (self.bev.grid.height, self.bev.grid.width)
        if tuple(self.tokenizer.input_size) != shape:
            if tuple(self.tokenizer.input_size) != TokenizerConfig().input_size:
                raise ValueError(f"tokenizer.input_size={self.tokenizer.input_size} differs from the BEV grid {shape}")
            object.__setattr__(self, "tokenizer", dataclasses.replace(self.tokenizer, input_size=shape))
        # One channel count: detector and tokenizer read C of the BEV (history channels included).
        # (the camera source's channels are its encoder's, known before it is trained: camera_bev.bev_channels)
        c = self.camera_bev.bev_channels if self.bev.source == "camera" else len(self.bev.channel_names)
        for name, sub, default in (("detector", self.detector, CenterPointConfig().in_channels),
                                   ("tokenizer", self.tokenizer, TokenizerConfig().in_channels)):
            if sub.in_channels != c:
                if sub.in_channels != default:
                    raise ValueError(f"{name}.in_channels={sub.in_channels} differs from the BEV's {c} channels "
                                     f"(bev.history.enabled={self.bev.history.enabled}); leave it unset")
                object.__setattr__(self, name, dataclasses.replace(sub, in_channels=c))
        self._derive_code_sizes()
        for rules, resolved in (("rec_channel_weights", "channel_weights"), ("rec_cell_focus", "cell_focus")):
            names = self.camera_bev.channel_names if self.bev.source == "camera" else self.bev.channel_names
            values = self.stage1.channel_weights(tuple(names), rules)
            if values and getattr(self.tokenizer, resolved) and values != getattr(self.tokenizer, resolved):
                raise ValueError(f"tokenizer.{resolved} and stage1.{rules} disagree; set stage1's only")
            if values:
                object.__setattr__(self, "tokenizer", dataclasses.replace(self.tokenizer, **{resolved: values}))


    def _check_camera_encoder(self) -> None:
        """A trained encoder at bev.camera_dir must be the one camera_bev describes (its channel count sizes the
        detector and the tokenizer); not yet trained (the pipeline trains it there first) is fine."""
        from .data.bev_camera import CONFIG_NAME, camera_bev_config, encoder_dir

        if not (encoder_dir(self.bev.camera_dir) / CONFIG_NAME).is_file():
            return
        saved = camera_bev_config(self.bev.camera_dir)
        if saved != self.camera_bev:
            diff = [f"{f.name}: {getattr(saved, f.name)} -> {getattr(self.camera_bev, f.name)}"
                    for f in dataclasses.fields(saved) if getattr(saved, f.name) != getattr(self.camera_bev, f.name)]
            raise ValueError(f"{encoder_dir(self.bev.camera_dir) / CONFIG_NAME}: the encoder was trained with another "
                             f"camera_bev ({'; '.join(diff)}); set camera_bev to its values or train another")

    def _apply_run_seed(self, seed: int) -> None:
        """Every training seed = `seed`: the camera encoder, Stage 0, Stage 1 (both phases), the head fine-tune, Stage 2 (its data
        order, the heads' and the backbone's initialisation) and Stage 3. The planner fit keeps its own
        (`stage2.planner_fit.seed`), as the ablation's seeds always did, so its earlier runs still resume.
        A section seed set to another value than its default beside the run seed is an error (which one wins?).
        """
        r = dataclasses.replace
        s2 = self.stage2
        sections = {"stage_bev": self.stage_bev, "stage0": self.stage0, "stage1_primary": self.stage1_primary,
                    "stage1_residual": self.stage1_residual, "head_finetune": self.head_finetune, "stage2": s2,
                    "stage2.model": s2.model, "stage2.model.vlm": s2.model.vlm, "stage3": self.stage3}
        for name, section in sections.items():  # every section seed defaults to 0
            if section.seed not in (0, seed):
                raise ValueError(f"seed={seed} and {name}.seed={section.seed}: set the run seed or the section's, "
                                 "not both")
        model = r(s2.model, seed=seed, vlm=r(s2.model.vlm, seed=seed))
        for name, value in (("stage_bev", r(self.stage_bev, seed=seed)), ("stage0", r(self.stage0, seed=seed)),
                            ("stage1_primary", r(self.stage1_primary, seed=seed)),
                            ("stage1_residual", r(self.stage1_residual, seed=seed)),
                            ("head_finetune", r(self.head_finetune, seed=seed)),
                            ("stage2", r(s2, seed=seed, model=model)), ("stage3", r(self.stage3, seed=seed))):
            object.__setattr__(self, name, value)

    def _derive_code_sizes(self) -> None:
        """One set of code sizes: the world model reads the tokenizer's (K_1, K_l, its H' x W' token grid, L - 1).

        Left unset (WorldModelConfig's 0 / -1) they follow the tokenizer; a size set to another value is an
        error, except num_residual_levels below L - 1 (a model that reads fewer levels: the primary-only
        ablation rows).
        """
        t, m = self.tokenizer, self.stage2.model
        h, w = (s // t.downsample for s in t.input_size)
        derived = {"num_codes": t.codebook_size, "num_cells": h * w, "residual_codebook_size": t.residual_codebook_size}
        for name, want in derived.items():
            have = getattr(m, name)
            if have and have != want:
                raise ValueError(f"stage2.model.{name}={have} differs from the tokenizer's {want} (derived from "
                                 f"tokenizer.* and bev.grid); leave it unset")
        levels = t.num_levels - 1
        if m.num_residual_levels > levels:
            raise ValueError(f"stage2.model.num_residual_levels={m.num_residual_levels} exceeds the tokenizer's "
                             f"L - 1 = {levels} (tokenizer.num_levels={t.num_levels}); leave it unset")
        resolved = {**derived, "num_residual_levels": levels if m.num_residual_levels < 0 else m.num_residual_levels}
        if m.motion_inputs:  # the number of motion values: B_t's ego-motion planes or the CAN-bus kinematics (vlm/motion_inputs.py)
            motion = EGO_DIM if m.motion_source == "can_bus" else len(ego_motion_channels(self.bev.channel_names))
            if not motion:
                raise ValueError("stage2.model.motion_inputs=true needs the BEV's ego-motion planes: set "
                                 "bev.history.enabled and bev.history.ego_motion")
            if m.num_motion and m.num_motion != motion:
                raise ValueError(f"stage2.model.num_motion={m.num_motion} differs from the {motion} motion values of "
                                 f"motion_source={m.motion_source!r}; leave it unset")
            resolved["num_motion"] = motion
        if any(getattr(m, k) != v for k, v in resolved.items()):
            object.__setattr__(self, "stage2", dataclasses.replace(self.stage2, model=dataclasses.replace(m, **resolved)))


def load_config(path: str | Path | None = None, overrides: list[str] | None = None, cls=None):
    """Defaults <- YAML file (after the presets its `base:` names) <- `key.sub=value` overrides (YAML values);
    `cls` defaults to TPSDriveConfig (configio.load_config is the generic form)."""
    return configio.load_config(cls or TPSDriveConfig, path, overrides)
