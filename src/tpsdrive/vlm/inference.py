"""TPS-Drive at inference (paper Sec. 3.3; issue 5 item 7): samples in, scene / world / boxes / trajectory out.

    planner = TPSDrive.from_pretrained("runs/demo/stage2")          # model + tokenizer + detection head
    outs = planner.plan([sample, ...], future_poses=[pose, ...])    # list[PlanOutput], one per sample

Per batch of samples (all in one pass, KV cache on):

    B_t  (B, C, H, W)  Sample.bev (required)        -- tokenizer.encode -->  current codes (B, L, H', W')
    prompt (SequenceBuilder.prefix_from_sample, level-0 codes as the purified BEV), left-padded
    ConstrainedDecoder.generate  -> s_t text (parses), N primary codes z(1)_{t+dt} (raster order),
                                    world_hidden (B, N, D) = the state that has just read z(1)_n
    residual heads g_l on world_hidden, argmax        -> z(l)_{t+dt}, l = 2..L      => world codes (B, L, H', W')
    tokenizer.decode(world codes, all L levels)       -> B~_{t+dt} (B, C, H, W), ego frame at t+dt
    detection head .predict                           -> boxes in the ego frame at t+dt (+ scores),
                                                         to GLOBAL with the ego pose at t+dt where given
    planner.sample(f_t, DDIM, fixed initial noise)    -> trajectory (B, 8, 3) (x, y, heading), ego frame at t
                                                         (with plan_check "bev": (S, B, 8, 3), one per residual
                                                         scale, from one denoising run: `sample_scales`)
    [polynomial_projection]                           -> the same, smoothed (planner config's policy_smoothing)
    [policy_headings]                                 -> headings from the waypoints (its policy_heading)
    [bev_check.choose on Sample.bev]                  -> (B, 8, 3): the candidate (or a turned / slower version)
                                                         that fails fewest BEV checks, nearest the preferred plan

Detection head. `head_dir` names a head fine-tuned on decoded features (what the paper scores
the forecast with); without it the frozen Stage-0 head is used. `PlanOutput.head` says which
("finetuned" | "frozen_stage0"); `TPSDrive.frozen_head` is always the Stage-0 head, so the
evaluation can report it beside the fine-tuned one (`TPSDrive.detect(codes, head=...)`).

Noise. With `generator=None` (the deterministic policy) the initial planner noise is the
planner config's `policy_noise`: zeros (the default), or a draw from a generator seeded by the
sample token (crc32, "per_sample"); either way a plan does not depend on the batch it was in.
With a generator, one (B, 8, 4) draw from it. The decode is greedy by default
(deterministic); `greedy=False` samples the scene / world tokens from `generator`. Every plan
is then projected as the planner config's `policy_smoothing` says ("none": as sampled).

Checkpoint layout (what `tpsdrive train sft` writes): `<out>/model` (TPSDriveModel.save_pretrained)
and `<out>/run_config.json` with "tokenizer_dir", "bev", "data". The Stage-0 detector is not
named there; it is taken from `detector_dir`, else run_config's "detector_dir" key, else the
demo layout (`<out>/../stage0/detector`).
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from ..constants import KEYFRAME_DT_S
from ..data.bev import CHANNELS, BEVGridConfig
from ..data.scene.template import SceneStruct
from ..eval.agent import Agent
from ..eval.planning import heading_from_waypoints
from ..fileio import read_json, unfinished_hint
from ..frames import Pose
from ..keys import ATTENTION_MASK, EGO_STATUS, IMAGE_GRID_THW, INPUT_IDS, PIXEL_VALUES
from ..perception.centerpoint import CenterPointHead
from ..planner.bev_check import choose
from ..planner.smoothing import SMOOTHING_DEGREES, polynomial_projection
from ..pretrained import state_sha256
from ..tokenizer.model import AgentCentricTokenizer
from ..types import Boxes, Sample, Targets
from .decoding import DecodingConfig
from .model import META_NAME, TPSDriveModel

# The planner settings that act at inference only (planner/configuration.py): what `set_planner_policy` may change
POLICY_FIELDS = ("residual_scale", "policy_noise", "policy_smoothing", "policy_heading", "plan_check", "check_scales",
                 "check_yaw_rates", "check_paces", "check_collision_horizon_s")
RUN_CONFIG = "run_config.json"  # = training.stage2_sft.RUN_CONFIG (not imported: keeps inference free of training)
MODEL_DIR = "model"
HEAD_FINETUNED, HEAD_FROZEN = "finetuned", "frozen_stage0"

__all__ = ["HEAD_FINETUNED", "HEAD_FROZEN", "PlanOutput", "TPSDrive"]


@dataclass
class PlanOutput:
    """One sample's plan.

    token: the sample token (keyframe t).
    scene: the parsed s_t; scene_text its decoded text.
    current_codes: (L, H', W') int64 codes of B_t (the tokenizer's encoding of Sample.bev).
    world_codes: (L, H', W') int64 forecast codes of B_{t+dt}: level 0 from the constrained
        decode, levels 1..L-1 the argmax of the residual heads.
    future_boxes: predicted boxes at t+dt in the ego frame AT t+dt; future_scores (M,) float64.
    future_boxes_global: the same in the global frame (None when no ego pose at t+dt was given).
    head: which detection head produced them ("finetuned" | "frozen_stage0").
    trajectory: (8, 3) float64 (x, y, heading), ego frame at t, 0.5 s steps.
    """

    token: str
    scene: SceneStruct
    scene_text: str
    current_codes: np.ndarray
    world_codes: np.ndarray
    future_boxes: Boxes
    future_scores: np.ndarray
    future_boxes_global: Boxes | None
    head: str
    trajectory: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)


def policy_headings(traj: torch.Tensor, mode: str) -> torch.Tensor:
    """(B, T, 3) plans -> the same with the headings of `PlannerConfig.policy_heading`: as planned, or recomputed
    from consecutive waypoints (`heading_from_waypoints`, the baselines' rule)."""
    if mode == "planned":
        return traj
    heading = torch.from_numpy(heading_from_waypoints(traj[..., :2].detach().cpu().numpy())).to(traj)
    return torch.cat([traj[..., :2], heading[..., None]], -1)


def _resolve_model_dir(directory: str | Path) -> tuple[Path, dict]:
    """(the TPSDriveModel dir, the run_config dict or {}) of a Stage-2 output dir or its model/ dir."""
    d = Path(directory)
    if (d / MODEL_DIR / META_NAME).is_file():
        model_dir, run_dir = d / MODEL_DIR, d
    elif (d / META_NAME).is_file():
        model_dir, run_dir = d, d.parent
    else:
        raise FileNotFoundError(f"{d}: no saved TPS-Drive model (expected {d / MODEL_DIR / META_NAME} or "
                                f"{d / META_NAME}){unfinished_hint(d / MODEL_DIR)}")
    rc_path = run_dir / RUN_CONFIG
    return model_dir, (resolve_bev_paths(read_json(rc_path, dict), run_dir) if rc_path.is_file() else {})


def run_config_of(directory: str | Path, required: bool = False) -> dict:
    """The run_config dict of a Stage-2/3 output dir or its model/ dir, without loading weights: {} when it has
    none, or with `required` FileNotFoundError / FileFormatError naming the run_config.json it lacks."""
    model_dir, run_config = _resolve_model_dir(directory)
    if required and not run_config:
        run_config = read_json(model_dir.parent / RUN_CONFIG, dict)  # raises naming the missing / bad file
    return run_config


def reader_of_run(run_config: dict, dataroot: str | Path, split: str | None, version: str | None = None):
    """The reader (with the raster BEV source) of a run config's data / BEV settings.

    version: the dataset version folder (e.g. v1.0-mini); default the run config's data.version
    (DataConfig's default, v1.0-synthetic, when the run config names none).
    """
    from ..configio import build
    from ..data.configuration import BEVConfig, DataConfig
    from ..data.datasets import make_reader
    from ..errors import ConfigError

    if "bev" not in run_config:  # a default BEV would be another input than the one the model was trained on
        raise ConfigError(f"the checkpoint's run config has no BEV settings (run_config.json missing or from another "
                          f"stage; keys: {sorted(run_config) or 'none'}): pass the `train sft` / `train grpo` output "
                          "directory, which holds its run_config.json")
    data = build(DataConfig, run_config.get("data", {}))
    if version is not None:
        data = dataclasses.replace(data, version=version)
    bev = build(BEVConfig, run_config.get("bev", {}))
    return make_reader(SimpleNamespace(data=data, bev=bev), str(dataroot), split)


def navsim_reader_of_run(run_config: dict, root: str | Path, split: str, scene_filter=None,
                         maps_root: str | Path | None = None):
    """A NavsimReader (data/navsim.py) with the run's BEV source and Δt: the same input the model was trained on,
    rendered from NAVSIM's annotations and nuPlan's map (no camera images: the presets' prompts read none)."""
    from ..configio import build
    from ..data.configuration import BEVConfig, DataConfig
    from ..data.datasets import make_bev_source
    from ..data.navsim import NavsimReader
    from ..errors import ConfigError

    if "bev" not in run_config:
        raise ConfigError("the checkpoint's run config has no BEV settings (run_config.json missing or from another "
                          "stage): pass the `train sft` / `train grpo` output directory")
    data = build(DataConfig, run_config.get("data", {}))
    bev = build(BEVConfig, run_config.get("bev", {}))
    return NavsimReader(root, split, scene_filter, images=False, delta_keyframes=data.delta_keyframes,
                        maps_root=maps_root, map_radius_m=data.map_radius_m, bev_source=make_bev_source(bev),
                        seed=data.seed)


def _tokenizer_dir(d: Path) -> Path:
    return d / "tokenizer" if (d / "tokenizer" / "config.json").is_file() else d


RECORDED_DIRS = ("tokenizer_dir", "detector_dir", "head_dir")  # upstream directories a run config records
RELATIVE = "_relative"  # run_config.json also records each as "<key>_relative" to the run directory


BEV_PATHS = ("camera_dir", "features_dir")  # the BEV sources' directories a run config's `bev` section may name


def relative_dirs(run_config: dict, run_dir: Path) -> dict:
    """``{"<key>_relative": path relative to run_dir}`` for the `RECORDED_DIRS` a run config holds (and
    ``"bev_<path>_relative"`` for its BEV source's directory), so a run directory moved together with its
    upstream directories still finds them (`recorded_dir`, `resolve_bev_paths`)."""
    import os

    out = {k + RELATIVE: os.path.relpath(run_config[k], Path(run_dir).resolve())
           for k in RECORDED_DIRS if run_config.get(k)}
    bev = run_config.get("bev") or {}
    out.update({f"bev_{k}{RELATIVE}": os.path.relpath(Path(bev[k]).resolve(), Path(run_dir).resolve())
                for k in BEV_PATHS if bev.get(k)})
    return out


def resolve_bev_paths(run_config: dict, run_dir: Path) -> dict:
    """``run_config`` with its ``bev.camera_dir`` / ``bev.features_dir`` found again after a move: the recorded path
    if it exists, else the same location relative to ``run_dir`` (`relative_dirs`), else as recorded (the source then
    names the missing directory)."""
    bev = run_config.get("bev")
    if not isinstance(bev, dict):
        return run_config
    fixed = dict(bev)
    for k in BEV_PATHS:
        relative = run_config.get(f"bev_{k}{RELATIVE}")
        if bev.get(k) and not Path(bev[k]).exists() and relative and (Path(run_dir) / relative).exists():
            fixed[k] = str((Path(run_dir) / relative).resolve())
    return {**run_config, "bev": fixed}


def recorded_dir(run_config: dict, key: str, run_dir: Path) -> str:
    """The directory a run config records under ``key``: the absolute path if it exists, else the same
    location relative to ``run_dir`` (the runs moved together); FileNotFoundError naming both otherwise."""
    recorded = run_config[key]
    if recorded is None or Path(recorded).exists():
        return recorded
    relative = run_config.get(key + RELATIVE)
    if relative is not None and (Path(run_dir) / relative).exists():
        return str((Path(run_dir) / relative).resolve())
    tried = f" or {Path(run_dir) / relative}" if relative is not None else ""
    raise FileNotFoundError(f"{Path(run_dir) / RUN_CONFIG}: {key} {recorded}{tried} does not exist (moved or removed?)")


def default_detector_dir(run_dir: Path, run_config: dict) -> str | Path | None:
    """The Stage-0 detector a run loads by default: run_config's "detector_dir", else `<run_dir>/../stage0`."""
    guess = Path(run_dir).parent / "stage0"
    return run_config.get("detector_dir") or (guess if (guess / "detector").is_dir() else None)


def _detector_dir(d: Path) -> Path:
    return d / "detector" if (d / "detector" / "config.json").is_file() else d


def _load_head(d: Path) -> CenterPointHead:
    head = CenterPointHead.from_pretrained(_detector_dir(d))
    head.freeze()
    return head.eval()


class TPSDrive(Agent):
    """The inference pipeline (module docstring). Build it with `from_pretrained`, or from parts.

    model: TPSDriveModel; tokenizer: the Stage-1 AgentCentricTokenizer its codes come from;
    frozen_head: the Stage-0 CenterPoint head; head: a head fine-tuned on decoded features (None:
    the frozen head scores the forecast). run_config: the Stage-2 run config (bev / data for
    `make_reader`). decoding: the DecodingConfig (its `greedy` is overridden per `plan` call).

    As an `Agent` (eval/agent.py, scored by eval/score.py): it reads the BEV, plans a trajectory and
    forecasts world codes, which it decodes itself (`forecast_decoder` is the pipeline).
    """

    name = "TPS-Drive"
    reads_bev = True

    def __init__(self, model: TPSDriveModel, tokenizer: AgentCentricTokenizer, frozen_head: CenterPointHead,
                 head: CenterPointHead | None = None, run_config: dict | None = None,
                 decoding: DecodingConfig | None = None) -> None:
        cfg = model.config
        tc = tokenizer.config
        cells = (tc.input_size[0] // tc.downsample) * (tc.input_size[1] // tc.downsample)
        levels = tokenizer.default_levels  # the trained levels (1 for a primary-phase tokenizer)
        if (cfg.num_codes, cfg.num_cells, cfg.num_residual_levels) != (tc.codebook_size, cells, levels - 1):
            raise ValueError(f"TPSDrive: the model's codes (K={cfg.num_codes}, N={cfg.num_cells}, "
                             f"L-1={cfg.num_residual_levels}) differ from the tokenizer's (K={tc.codebook_size}, "
                             f"N={cells}, L-1={levels - 1})")
        self.model, self.tokenizer = model.eval(), tokenizer.eval()
        self.frozen_head = frozen_head.eval()
        self.head = (head if head is not None else frozen_head).eval()
        self.head_kind = HEAD_FINETUNED if head is not None else HEAD_FROZEN
        self.run_config = run_config or {}
        self.decoding = decoding or DecodingConfig()
        self.builder = model.builder
        self.decoder = model.decoder()
        self.grid_shape = (tc.input_size[0] // tc.downsample, tc.input_size[1] // tc.downsample)
        self.motion_channels: list[int] = []
        if cfg.motion_inputs and cfg.motion_source == "planes":  # B_t's ego-motion planes, by name in the run's BEV channels
            from ..configio import build
            from ..data.bev import ego_motion_channels
            from ..data.configuration import BEVConfig

            self.motion_channels = ego_motion_channels(build(BEVConfig, self.run_config.get("bev", {})).channel_names)
            if len(self.motion_channels) != cfg.num_motion:
                raise ValueError(f"TPSDrive: the model reads {cfg.num_motion} ego-motion values (motion_inputs) but the "
                                 f"run's BEV has {len(self.motion_channels)} ego-motion planes (bev.history.ego_motion)")

        if model.config.planner.plan_check == "bev":
            self._check_grid()  # a BEV the check cannot read is refused here, not at the first plan

    def set_planner_policy(self, overrides: dict) -> None:
        """Change the planner's inference-time settings (`POLICY_FIELDS`: how a trained planner's sample becomes
        the plan) for every later `plan`, e.g. {"plan_check": "bev", "check_yaw_rates": [-0.1, 0.1]}; values are
        checked as a config's are (a bad key or value names itself)."""
        from ..configio import build, to_dict
        from ..errors import ConfigError

        bad = sorted(set(overrides) - set(POLICY_FIELDS))
        if bad:
            raise ConfigError(f"planner setting {bad[0]!r} is not an inference-time setting; expected one of "
                              f"{', '.join(POLICY_FIELDS)}")
        cfg = build(type(self.model.planner.config), {**to_dict(self.model.planner.config), **overrides}, "planner")
        self.model.planner.config = cfg
        if cfg.plan_check == "bev":
            self._check_grid()

    def _check_grid(self) -> BEVGridConfig:
        """The BEV grid of `planner.plan_check: bev`, whose channels must begin with the raster's (bev_check)."""
        from ..configio import build
        from ..data.configuration import BEVConfig

        bev = build(BEVConfig, self.run_config.get("bev", {}))
        if tuple(bev.channel_names[:len(CHANNELS)]) != CHANNELS:
            raise ValueError(f"TPSDrive: planner.plan_check='bev' reads the raster BEV's channels {CHANNELS[:3]}...; "
                             f"the run's BEV (bev.source={bev.source!r}) has {tuple(bev.channel_names[:3])}...")
        return bev.grid

    def _checked(self, candidates: torch.Tensor, samples: Sequence[Sample]) -> torch.Tensor:
        """(S, B, T, 3) candidates, the preferred first -> (B, T, 3): `bev_check.choose` on each sample's BEV."""
        cfg, grid = self.model.planner.config, self._check_grid()
        headings = heading_from_waypoints if cfg.policy_heading == "waypoints" else None
        plans = [choose(candidates[:, i].double().numpy(), s.bev, grid, cfg.check_yaw_rates, cfg.check_paces,
                        headings, collision_horizon_s=cfg.check_collision_horizon_s)[0] for i, s in enumerate(samples)]
        return torch.from_numpy(np.stack(plans)).to(candidates.dtype)

    @property
    def forecast_decoder(self) -> TPSDrive:
        return self

    def describe(self) -> dict:
        return {"head": self.head_kind}

    @classmethod
    def from_pretrained(cls, model_dir: str | Path, tokenizer_dir: str | Path | None = None,
                        detector_dir: str | Path | None = None, head_dir: str | Path | None = None,
                        decoding: DecodingConfig | None = None) -> TPSDrive:
        """Load a Stage-2 output (`<out>` or `<out>/model`) with its tokenizer and detection head(s).

        tokenizer_dir: default run_config["tokenizer_dir"]. detector_dir: the Stage-0 output (or
        its detector/ dir); default run_config["detector_dir"], else `<out>/../stage0`. head_dir:
        a head fine-tuned on decoded features; default run_config["head_dir"] if present, else none.
        """
        mdir, rc = _resolve_model_dir(model_dir)
        given = {"tokenizer_dir": tokenizer_dir, "detector_dir": detector_dir, "head_dir": head_dir}
        # the recorded upstream dirs the caller did not pass, found where the run now lies (`recorded_dir`)
        rc = {**rc, **{k: recorded_dir(rc, k, mdir.parent) for k in RECORDED_DIRS if k in rc and given[k] is None}}
        if tokenizer_dir is None:
            if "tokenizer_dir" not in rc:
                raise FileNotFoundError(f"{mdir}: no {RUN_CONFIG} naming the tokenizer; pass tokenizer_dir")
            tokenizer_dir = rc["tokenizer_dir"]
        if detector_dir is None:
            detector_dir = default_detector_dir(mdir.parent, rc)
            if detector_dir is None:
                raise FileNotFoundError(f"{mdir}: the run config names no Stage-0 detector and "
                                        f"{mdir.parent.parent / 'stage0'} holds none; pass detector_dir")
        head_dir = head_dir if head_dir is not None else rc.get("head_dir")
        model = TPSDriveModel.from_pretrained(mdir)
        tokenizer = AgentCentricTokenizer.from_pretrained(str(_tokenizer_dir(Path(tokenizer_dir))))
        trained_with = rc.get("tokenizer_sha256") or (rc.get("upstream_sha256") if rc.get("stage") == "sft" else None)
        if trained_with:  # the codes the model reads must be the ones it was trained on
            now = state_sha256(tokenizer.state_dict())
            if now != trained_with:
                raise ValueError(f"{_tokenizer_dir(Path(tokenizer_dir))}: tokenizer sha256 {now[:12]}… is not the one "
                                 f"{mdir} was trained with ({trained_with[:12]}…, its {RUN_CONFIG}): it was retrained "
                                 "or replaced; pass the original (--tokenizer) or train Stage 2 again")
        frozen = _load_head(Path(detector_dir))
        head = _load_head(Path(head_dir)) if head_dir is not None else None
        return cls(model, tokenizer, frozen, head, rc, decoding)

    def make_reader(self, dataroot: str | Path, split: str | None, version: str | None = None):
        """The reader (with the raster BEV source) of the checkpoint's data / BEV settings (`reader_of_run`).

        The run config's ``bev`` decides the channels (grid, noise, history; a run saved before
        ``bev.history`` existed reads without history); they must match the tokenizer's in_channels.
        """
        from ..configio import build
        from ..data.configuration import BEVConfig

        bev = build(BEVConfig, self.run_config.get("bev", {}))
        c, tc = len(bev.channel_names), self.tokenizer.config.in_channels
        if c != tc:
            raise ValueError(f"TPSDrive.make_reader: the run config's BEV has {c} channels "
                             f"(history enabled={bev.history.enabled}), the tokenizer reads {tc}")
        return reader_of_run(self.run_config, dataroot, split, version)

    @property
    def device(self) -> torch.device:
        return self.model.backbone.hf_model.device

    # -- pieces ---------------------------------------------------------------------------------

    @torch.no_grad()
    def encode(self, bevs: Sequence[np.ndarray]) -> torch.Tensor:
        """(B,) (C, H, W) BEV maps -> (B, L, H', W') int64 codes of every trained level."""
        dev = next(self.tokenizer.parameters()).device
        return self.tokenizer.encode(torch.from_numpy(np.stack(bevs)).float().to(dev),
                                     levels=self.tokenizer.default_levels).cpu()

    @torch.no_grad()
    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, L, H', W') codes -> (B, C, H, W) decoded BEV (all L levels)."""
        dev = next(self.tokenizer.parameters()).device
        return self.tokenizer.decode(codes.to(dev)).cpu()

    @torch.no_grad()
    def detect(self, codes: torch.Tensor, head: CenterPointHead | None = None) -> list[tuple[Boxes, np.ndarray]]:
        """(B, L, H', W') codes -> decoded BEV -> per-sample (ego-frame boxes of that BEV, scores); `head` default self.head."""
        head = head or self.head
        bev = self.decode(codes)
        return head.predict(bev.to(next(head.parameters()).device))

    def _noise(self, tokens: Sequence[str], generator: torch.Generator | None) -> torch.Tensor:
        """(B, 8, 4) initial normalised planner features (module docstring, "Noise")."""
        shape = (self.model.planner.config.horizon, 4)
        if generator is not None:
            return torch.randn((len(tokens), *shape), generator=generator, device=generator.device)
        if self.model.planner.config.policy_noise == "zeros":
            return torch.zeros((len(tokens), *shape))
        return torch.stack([torch.randn(shape, generator=torch.Generator().manual_seed(zlib.crc32(t.encode())))
                            for t in tokens])

    # -- the plan -------------------------------------------------------------------------------

    @torch.no_grad()
    def plan(self, samples: Sequence[Sample], targets: Sequence[Targets] | None = None, *,
             generator: torch.Generator | None = None, greedy: bool = True,
             future_poses: Sequence[Pose | None] | None = None) -> list[PlanOutput]:
        """Plan a batch of samples (module docstring); the `Agent` interface of eval/agent.py.

        targets: unused (TPS-Drive is not privileged; the argument is the interface's).
        future_poses: ego -> global at t+dt per sample (or None), for `PlanOutput.future_boxes_global`.
        """
        if not samples:
            return []
        missing = [s.token for s in samples if s.bev is None]
        if missing:
            raise ValueError(f"TPSDrive.plan: sample {missing[0]!r} has no BEV (Sample.bev is None); read it with a "
                             "reader that has a bev_source (TPSDrive.make_reader)")
        if future_poses is not None and len(future_poses) != len(samples):
            raise ValueError(f"TPSDrive.plan: {len(future_poses)} future poses for {len(samples)} samples")
        clock = time.perf_counter
        t0 = clock()
        b, h, w = len(samples), *self.grid_shape
        current = self.encode([s.bev for s in samples])  # (B, L, H', W')
        t_enc = clock()
        seqs = [self.builder.prefix_from_sample(s, current[i, 0]) for i, s in enumerate(samples)]
        batch = self.builder.collate(seqs, padding_side="left")
        cfg = dataclasses.replace(self.decoding, greedy=bool(greedy))
        cur_res = current[:, 1:].flatten(2)  # (B, L-1, N) B_t's residual codes (L-1 = 0 for a primary-only tokenizer)
        motion = None
        if self.model.config.motion_inputs:  # the model's motion values m (vlm/motion_inputs.py)
            from ..data.bev import ego_motion_values
            from .motion_inputs import motion_values

            if self.model.config.motion_source == "can_bus" and any(s.kinematics is None for s in samples):
                raise ValueError("TPSDrive.plan: motion_source='can_bus' reads the kinematics at t; a sample has none")
            planes = np.stack([ego_motion_values(s.bev, self.motion_channels) for s in samples])
            kinematics = (np.stack([s.kinematics.vector() for s in samples])
                          if self.model.config.motion_source == "can_bus" else None)
            motion = torch.from_numpy(motion_values(self.model.config.motion_source, planes, kinematics))
        out = self.decoder.generate(batch[INPUT_IDS], batch[ATTENTION_MASK], pixel_values=batch.get(PIXEL_VALUES),
                                    image_grid_thw=batch.get(IMAGE_GRID_THW), config=cfg, generator=generator,
                                    current_residual=cur_res, current_motion=motion)
        t_dec = clock()
        primary = out.world_codes.cpu()  # (B, N)
        levels = [primary]
        if self.model.config.num_residual_levels:
            res = self.model.residual_code_logits(out.world_hidden.float(), cur_res).argmax(-1)  # (B, N, L-1)
            levels += list(res.permute(2, 0, 1).cpu())
        world = torch.stack(levels, 1).reshape(b, -1, h, w).long()  # (B, L, H', W')
        t_res = clock()
        dets = self.detect(world)
        t_det = clock()
        cond, mask = out.condition()
        noise = self._noise([s.token for s in samples], generator)
        if self.model.config.planner.ego_dim:
            if any(s.kinematics is None for s in samples):
                raise ValueError("TPSDrive.plan: this planner reads the ego status; a sample has no kinematics")
            batch[EGO_STATUS] = torch.from_numpy(np.stack([s.kinematics.vector() for s in samples])).float()
        inputs = {k: (None if v is None else v.to(cond.device)) for k, v in self.model.planner_inputs(batch, mask).items()}
        pcfg = self.model.planner.config
        checked = pcfg.plan_check == "bev"
        scales = (pcfg.residual_scale, *pcfg.check_scales) if checked else (pcfg.residual_scale,)
        traj = self.model.planner.sample_scales(scales, cond, mask, generator=generator, noise=noise.to(cond.device),
                                                **inputs).cpu()  # (S, B, 8, 3), the preferred plan first
        flat = traj.flatten(0, 1)
        if pcfg.policy_smoothing != "none":  # projected onto polynomials in time (planner/smoothing.py)
            flat = polynomial_projection(flat, KEYFRAME_DT_S, SMOOTHING_DEGREES[pcfg.policy_smoothing])
        traj = policy_headings(flat, pcfg.policy_heading).view(traj.shape)
        traj = self._checked(traj, samples) if checked else traj[0]
        t_plan = clock()
        timings = {**{f"decode_{k}": v for k, v in out.timings.items()}, "encode": t_enc - t0,
                   "decode": t_dec - t_enc, "residual_heads": t_res - t_dec, "detect": t_det - t_res,
                   "diffusion": t_plan - t_det, "total": t_plan - t0, "batch": b}
        results = []
        for i, s in enumerate(samples):
            boxes, scores = dets[i]
            pose = future_poses[i] if future_poses is not None else None
            results.append(PlanOutput(
                token=s.token, scene=self.builder.template.parse(out.scene_texts[i]), scene_text=out.scene_texts[i],
                current_codes=current[i].numpy(), world_codes=world[i].numpy(), future_boxes=boxes,
                future_scores=scores, future_boxes_global=boxes.transformed(pose) if pose is not None else None,
                head=self.head_kind, trajectory=traj[i].double().numpy(), timings=timings))
        return results
