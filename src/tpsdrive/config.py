"""Typed configuration: dataclasses are the single source of truth; YAML presets override them.

    cfg = load_config("configs/demo.yaml", overrides=["data.n_scenes=4"])

Unknown keys, wrong types and bad values fail with one line naming the dotted key, the bad
value and what was expected. Tuples are written as YAML lists. `to_dict(cfg)` gives the
resolved config (saved next to every output).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .data.bev import CHANNELS, BEVGridConfig, BEVHistoryConfig, PerceptionNoiseConfig, history_channel_names
from .data.world.generate import WorldConfig
from .errors import ConfigError  # re-exported: the one definition is in errors.py (imported by the CLI alone)
from .perception.centerpoint import CenterPointConfig
from .rl.rewards import RewardConfig
from .tokenizer.configuration import TokenizerConfig
from .training.loop import TrainConfig
from .training.planner_fit import PlannerFitConfig
from .vlm.model import WorldModelConfig


@dataclass(frozen=True)
class DataConfig:
    """Where the dataset lives and, for the synthetic world, how to make it."""

    dataroot: str = ""  # nuScenes-format dataroot (synthetic, or a real nuScenes copy); "" = <demo --out>/data
    version: str = "v1.0-synthetic"  # e.g. v1.0-mini / v1.0-trainval for real nuScenes
    train_split: str = "synthetic_train"
    val_split: str = "synthetic_val"
    n_scenes: int = 10  # synthetic world only
    seed: int = 0
    workers: int = 2  # generator processes
    delta_keyframes: int = 1  # Δt of the world model, in keyframes (0.5 s each)
    map_radius_m: float = 75.0  # vector-map crop around the ego (covers the ±51.2 m BEV at any heading)
    require_maps: bool = True  # a scene without its maps/expansion/<location>.json is an error; false = no maps

    def __post_init__(self) -> None:
        if self.n_scenes < 1:
            raise ValueError(f"{self.n_scenes=} must be >= 1")
        if self.workers < 1:
            raise ValueError(f"{self.workers=} must be >= 1")
        if self.delta_keyframes < 1:
            raise ValueError(f"{self.delta_keyframes=} must be >= 1")
        if self.map_radius_m <= 0:
            raise ValueError(f"{self.map_radius_m=} must be > 0")


@dataclass(frozen=True)
class BEVConfig:
    """The raster BEV source (privileged, simulated perception).

    grid: the BEV grid (ego frame). noise: the perception-noise model.
    history: past keyframes' BEVs aligned into the current frame (`BEVHistoryConfig`). Off by default so
        that a run config saved before it existed (no ``bev.history`` key) reads the channels it was
        trained on; every preset switches it on.
    """

    grid: BEVGridConfig = field(default_factory=BEVGridConfig)
    noise: PerceptionNoiseConfig = field(default_factory=PerceptionNoiseConfig)
    history: BEVHistoryConfig = field(default_factory=BEVHistoryConfig)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The C channel names of B_t: the raster's `CHANNELS`, then the history channels (if enabled)."""
        return history_channel_names(CHANNELS, self.history)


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


STAGE2_VARIANTS = ("tps_drive", "tps_drive_ego")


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
    planner_fit: PlannerFitConfig | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encode_batch_size < 1:
            raise ValueError(f"{self.encode_batch_size=} must be >= 1")
        object.__setattr__(self, "variants", tuple(self.variants))
        bad = [v for v in self.variants if v not in STAGE2_VARIANTS]
        if bad or not self.variants or len(set(self.variants)) != len(self.variants):
            raise ValueError(f"stage2.variants={list(self.variants)}: expected a non-empty subset of {list(STAGE2_VARIANTS)}")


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

    def __post_init__(self) -> None:
        # One BEV grid: the detector reads bev.grid (a detector.grid of its own must agree).
        if self.detector.grid != self.bev.grid:
            if self.detector.grid != BEVGridConfig():
                raise ValueError(f"detector.grid={self.detector.grid} differs from bev.grid={self.bev.grid}; set bev.grid only")
            object.__setattr__(self, "detector", dataclasses.replace(self.detector, grid=self.bev.grid))
        shape = (self.bev.grid.height, self.bev.grid.width)
        if tuple(self.tokenizer.input_size) != shape:
            if tuple(self.tokenizer.input_size) != TokenizerConfig().input_size:
                raise ValueError(f"tokenizer.input_size={self.tokenizer.input_size} differs from the BEV grid {shape}")
            object.__setattr__(self, "tokenizer", dataclasses.replace(self.tokenizer, input_size=shape))
        # One channel count: detector and tokenizer read C of the BEV (history channels included).
        c = len(self.bev.channel_names)
        for name, sub, default in (("detector", self.detector, CenterPointConfig().in_channels),
                                   ("tokenizer", self.tokenizer, TokenizerConfig().in_channels)):
            if sub.in_channels != c:
                if sub.in_channels != default:
                    raise ValueError(f"{name}.in_channels={sub.in_channels} differs from the BEV's {c} channels "
                                     f"(bev.history.enabled={self.bev.history.enabled}); leave it unset")
                object.__setattr__(self, name, dataclasses.replace(sub, in_channels=c))
        for rules, resolved in (("rec_channel_weights", "channel_weights"), ("rec_cell_focus", "cell_focus")):
            values = self.stage1.channel_weights(tuple(self.bev.channel_names), rules)
            if values and getattr(self.tokenizer, resolved) and values != getattr(self.tokenizer, resolved):
                raise ValueError(f"tokenizer.{resolved} and stage1.{rules} disagree; set stage1's only")
            if values:
                object.__setattr__(self, "tokenizer", dataclasses.replace(self.tokenizer, **{resolved: values}))


def _convert(tp, value, key: str):
    """Build a value of type `tp` from plain YAML data, recursing into dataclasses."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key or '<root>'}: expected a mapping for {tp.__name__}, got {value!r}")
        return build(tp, value, key)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{key}: expected {len(args)} values, got {value!r}")
        return tuple(_convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def build(cls, values: dict, prefix: str = ""):
    """Instantiate dataclass `cls` from a (nested) dict; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - names)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"unknown config key {where}{unknown[0]!s}; expected one of: {', '.join(sorted(names))}")
    kwargs = {k: _convert(hints[k], v, f"{prefix}.{k}" if prefix else k) for k, v in values.items()}
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{prefix or cls.__name__}: {e}") from None


def to_dict(cfg) -> dict:
    """The resolved config as plain data (tuples become lists)."""

    def plain(v):
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def _set_dotted(tree: dict, dotted: str, raw: str) -> None:
    keys = dotted.split(".")
    node = tree
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {dotted}: {k} is not a section")
    node[keys[-1]] = yaml.safe_load(raw)


BASE_KEY = "base"  # a preset may start from another: `base: demo.yaml` (path relative to the preset)


def _deep_merge(base: dict, top: dict) -> dict:
    """`top` over `base`, recursively for nested mappings (lists and scalars are replaced)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_tree(p: Path, seen: tuple[Path, ...] = ()) -> dict:
    """The mapping of a YAML preset, its `base:` chain merged underneath."""
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist")
    if p.resolve() in seen:
        raise ConfigError(f"config file {p}: its {BASE_KEY}: chain loops back to itself")
    try:
        tree = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {str(e).splitlines()[0]}") from None
    if not isinstance(tree, dict):
        raise ConfigError(f"config file {p}: expected a mapping at the top level, got {type(tree).__name__}")
    base = tree.pop(BASE_KEY, None)
    if base is None:
        return tree
    if not isinstance(base, str):
        raise ConfigError(f"config file {p}: {BASE_KEY}: {base!r} must be a file name")
    return _deep_merge(_read_tree(p.parent / base, (*seen, p.resolve())), tree)


def load_config(path: str | Path | None = None, overrides: list[str] | None = None, cls=TPSDriveConfig):
    """Defaults <- YAML file (after the presets its `base:` names) <- `key.sub=value` overrides (YAML values)."""
    tree: dict = _read_tree(Path(path)) if path is not None else {}
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key.sub=value")
        key, raw = item.split("=", 1)
        _set_dotted(tree, key.strip(), raw)
    return build(cls, tree)
