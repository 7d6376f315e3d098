"""The stage sequence of one TPS-Drive run and the run directory it writes, defined once.

    pipe = Pipeline(cfg, dataroot, out)
    for step in pipe.steps():       # in order; each trains its stage (or resumes it, or reuses a finished one)
        product = step.run()         # the stage's product: a head, a tokenizer, or the run dir of a Stage-2 / 3 model

`make demo` (demo.py) walks these steps and scores after the ones it reports; `tpsdrive train all`
walks them and scores nothing. Changing the order or adding a stage is one edit here.

    <out>/bev               the camera BEV encoder (only with bev.source: camera and no bev.camera_dir given)
    <out>/stage0            Stage 0: the CenterPoint head on current-frame BEV, then frozen
    <out>/stage1_primary    Stage 1, phase primary: the task-guided primary codebook (frozen head's losses)
    <out>/stage1_residual   Stage 1, phase residual: the L-1 residual codebooks, the primary frozen
    <out>/stage1_head       a copy of the frozen head fine-tuned on decoded BEV (scores the forecasts)
    <out>/stage2[_ego]      Stage 2: SFT of each variant in cfg.stage2.variants (TPS-Drive, TPS-Drive*)
    <out>/stage3[_ego]      Stage 3: GRPO of the first variant (when cfg.stage3.in_demo)

Every stage trains through training/loop.py, which resumes from `<dir>/checkpoint-last` and skips a
finished run, so walking the steps again costs only the loading.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..config import TPSDriveConfig

__all__ = ["BEV_DIR", "HEAD_DIR", "STAGE2_DIRS", "STAGE3_DIRS", "VARIANTS", "Pipeline", "Step", "variant_config"]

HEAD_DIR = "stage1_head"  # the head fine-tuned on decoded features
BEV_DIR = "bev"  # the camera BEV encoder, trained first when bev.source is camera and bev.camera_dir is unset
STAGE2_DIRS = {"tps_drive": "stage2", "tps_drive_ego": "stage2_ego"}
STAGE3_DIRS = {"tps_drive": "stage3", "tps_drive_ego": "stage3_ego"}
VARIANTS = (("tps_drive", "TPS-Drive", False), ("tps_drive_ego", "TPS-Drive*", True))  # key, name, ego status


def variant_config(cfg: TPSDriveConfig, variant: str) -> TPSDriveConfig:
    """`cfg` for one of VARIANTS: the prompt's ego status switched on (TPS-Drive*) or off (TPS-Drive), after the
    variant's `stage2.variant_model` overrides (its derived sizes derived again by TPSDriveConfig)."""
    r = dataclasses.replace
    ego_status = dict((key, ego) for key, _, ego in VARIANTS)[variant]
    m = cfg.stage2.variant_model_config(variant)
    return r(cfg, stage2=r(cfg.stage2, model=r(m, prompt=r(m.prompt, ego_status=ego_status))))


@dataclass
class Step:
    """One stage of the sequence.

    key: "stage_bev" | "stage0" | "stage1_primary" | "stage1_residual" | "head_finetune" | "stage2_sft_<variant>" |
        "stage3_grpo_<variant>". title: what it does, printed. out: its directory. steps: its training budget.
    variant / name: the Stage-2 / 3 variant key ("tps_drive") and its table name ("TPS-Drive").
    run: trains the stage and returns its product.
    """

    key: str
    title: str
    out: Path
    steps: int
    run: Callable[[], object]
    variant: str | None = None
    name: str | None = None


class Pipeline:
    """Stage 0 -> Stage 1 primary -> Stage 1 residual -> head fine-tune -> Stage 2 per variant -> Stage 3 (module
    docstring). Products of earlier steps (`head`, `tokenizer`) are kept for the later ones and the caller."""

    def __init__(self, cfg: TPSDriveConfig, dataroot: str | Path, out: str | Path, progress: bool = True) -> None:
        self.train_camera_bev = cfg.bev.source == "camera" and not cfg.bev.camera_dir
        if self.train_camera_bev:  # the camera encoder is trained first, into <out>/bev, and read from there
            cfg = dataclasses.replace(cfg, bev=dataclasses.replace(cfg.bev, camera_dir=str(Path(out).resolve() / BEV_DIR)))
        self.cfg, self.dataroot, self.out, self.progress = cfg, Path(dataroot), Path(out), progress
        self.head = self.tokenizer = self.tuned_head = None

    @functools.cached_property
    def train_reader(self):
        from ..data.datasets import make_reader

        return make_reader(self.cfg, self.dataroot, self.cfg.data.train_split)

    @functools.cached_property
    def train_frames(self):
        from ..data.datasets import BEVFrames

        return BEVFrames(self.train_reader, progress=self.progress)

    def steps(self) -> list[Step]:
        cfg, out = self.cfg, self.out
        steps = [Step("stage_bev", "the camera BEV encoder (bev.source: camera)", out / BEV_DIR, cfg.stage_bev.steps,
                      self._stage_bev)] if self.train_camera_bev else []
        steps += [
            Step("stage0", "Stage 0: CenterPoint head on current-frame BEV", out / "stage0", cfg.stage0.steps,
                 self._stage0),
            Step("stage1_primary", "Stage 1: task-guided primary codebook", out / "stage1_primary",
                 cfg.stage1_primary.steps, self._stage1_primary),
            Step("stage1_residual", "Stage 1: residual codebooks (primary frozen)", out / "stage1_residual",
                 cfg.stage1_residual.steps, self._stage1_residual),
            Step("head_finetune", "fine-tuning a copy of the head on decoded training features (it scores the "
                 "forecasts)", out / HEAD_DIR, cfg.head_finetune.steps, self._head_finetune),
        ]
        variants = [v for v in VARIANTS if v[0] in cfg.stage2.variants]
        for i, (key, name, ego) in enumerate(variants):
            vcfg = variant_config(cfg, key)
            steps.append(Step(f"stage2_sft_{key}", f"Stage 2: SFT of {name} (the VLM world model and the diffusion "
                              "planner)", out / STAGE2_DIRS[key], cfg.stage2.steps,
                              functools.partial(self._stage2, vcfg, out / STAGE2_DIRS[key]), key, name))
            if i == 0 and cfg.stage3.in_demo:  # Stage 3 refines the first variant
                steps.append(Step(f"stage3_grpo_{key}", f"Stage 3: reward-driven refinement of {name}",
                                  out / STAGE3_DIRS[key], cfg.stage3.steps,
                                  functools.partial(self._stage3, vcfg, out / STAGE2_DIRS[key], out / STAGE3_DIRS[key]),
                                  key, f"{name} + Stage 3"))
        return steps

    # -- the stages --------------------------------------------------------------------------------

    def _stage_bev(self):
        from ..data.datasets import make_reader
        from .stage_bev import CameraFrames, train_camera_bev

        frames = CameraFrames(make_reader(self.cfg, self.dataroot, self.cfg.data.train_split, with_bev=False), self.cfg,
                              progress=self.progress)
        return train_camera_bev(self.cfg, frames, self.out / BEV_DIR, progress=self.progress)

    def _stage0(self):
        from .stage0_detector import train_detector

        self.head = train_detector(self.cfg, self.train_frames, self.out / "stage0", progress=self.progress)
        self.head.freeze()
        return self.head

    def _stage1_primary(self):
        from .stage1_tokenizer import train_tokenizer

        return train_tokenizer(self.cfg, self.train_frames, self.out / "stage1_primary", "primary", head=self.head,
                               progress=self.progress)

    def _stage1_residual(self):
        from .stage1_tokenizer import train_tokenizer

        self.tokenizer = train_tokenizer(self.cfg, self.train_frames, self.out / "stage1_residual", "residual",
                                         primary_dir=self.out / "stage1_primary", progress=self.progress)
        return self.tokenizer

    def _head_finetune(self):
        from .head_finetune import finetune_head

        self.tuned_head = finetune_head(self.cfg, self.head, self.train_frames, self.out / HEAD_DIR, self.tokenizer,
                                        self.cfg.tokenizer.num_levels, progress=self.progress)
        return self.tuned_head

    def _stage2(self, vcfg: TPSDriveConfig, out: Path) -> Path:
        from .stage2_sft import train_sft

        train_sft(vcfg, self.train_reader, self.out / "stage1_residual", out, progress=self.progress,
                  detector_dir=self.out / "stage0", head_dir=self.out / HEAD_DIR)
        return out

    def _stage3(self, vcfg: TPSDriveConfig, sft_dir: Path, out: Path) -> Path:
        from .stage3_grpo import train_grpo

        train_grpo(vcfg, self.train_reader, sft_dir, out, progress=self.progress)
        return out
