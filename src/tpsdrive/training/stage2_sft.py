"""Stage 2: supervised fine-tuning of the TPS-Drive model (paper Sec. 3.4, Stage 2).

    tpsdrive train sft --tokenizer runs/demo/stage1r --config configs/demo.yaml --out runs/demo/stage2
    torchrun --nproc_per_node 2 -m tpsdrive.cli train sft ...        # the same code, 2 CPU processes (gloo)
    accelerate launch -m tpsdrive.cli train sft ...                  # GPUs

setup -> train (the shared loop) -> save:

1. the FROZEN Stage-1 tokenizer encodes every training keyframe's BEV once; with the rule
   labels s_t, commands, kinematics and GT trajectories this is cached in
   `<out>/sft_cache/` under a key of the tokenizer's weights (data/sft_dataset.py), so a
   re-run or a resumed run reads the cache (with several processes the main one writes it
   and the others read it);
2. the model (TPSDriveModel of `stage2.model`) is built, its planner's trajectory normaliser
   fitted on the training trajectories (saved with the weights);
3. the shared loop (training/loop.py) optimises loss = L_scene + L_world + L_plan (+ the
   marker CE; weights in stage2.model) with gradient accumulation, mixed precision where the
   device has it, checkpoints and exact resume; each loss term goes to TensorBoard (or
   scalars.jsonl, see training/scalars.py) every `log_every` steps;
4. `<out>/model` (TPSDriveModel.save_pretrained) is written at every checkpoint, and
   `<out>/run_config.json` names the upstream tokenizer (directory and SHA-256).

Parts of the backbone that the prompt never feeds get no gradient, so they are frozen here:
with `prompt.cameras = ()` that is the whole vision tower (DDP requires every trainable
parameter to take part in the loss).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from ..config import ConfigError, TPSDriveConfig, to_dict
from ..data.sft_dataset import SFTDataset, SFTSamples, load_or_encode
from ..pretrained import state_sha256
from ..tokenizer.model import AgentCentricTokenizer
from ..vlm.backbone import VISUAL
from ..vlm.inference import relative_dirs
from ..vlm.model import TPSDriveModel, WorldModelConfig
from ..vlm.motion_inputs import with_motion_source
from .loop import dataset_record, train
from .planner_fit import fit_planner
from .scalars import ScalarLog
from .stage1_tokenizer import TOKENIZER_DIR

MODEL_DIR = "model"
PLANNER_FIT_DIR = "planner_fit"
CACHE_DIR = "sft_cache"
RUN_CONFIG = "run_config.json"
DATAROOT_READ = "dataroot_read"  # run_config.json: the resolved dataroot of the training reader


def resolve_tokenizer_dir(directory: str | Path) -> Path:
    """A Stage-1 output dir (holding `tokenizer/`) or the tokenizer dir itself."""
    d = Path(directory)
    if (d / TOKENIZER_DIR).is_dir():
        return d / TOKENIZER_DIR
    if not (d / "config.json").is_file():
        raise FileNotFoundError(f"{d}: no Stage-1 tokenizer (expected {d / TOKENIZER_DIR} or a saved tokenizer)")
    return d


def check_code_sizes(model_cfg: WorldModelConfig, tokenizer: AgentCentricTokenizer) -> None:
    """The world model's code sizes must be the tokenizer's; ConfigError (one line) naming the overrides."""
    t = tokenizer.config
    levels = tokenizer.default_levels  # 1 for a primary-phase tokenizer (its residual codebooks never trained)
    h, w = (s // t.downsample for s in t.input_size)
    want = {"num_codes": t.codebook_size, "num_cells": h * w, "num_residual_levels": levels - 1}
    if levels > 1:
        want["residual_codebook_size"] = t.residual_codebook_size
    bad = {k: v for k, v in want.items() if getattr(model_cfg, k) != v}
    if set(bad) == {"num_residual_levels"}:  # e.g. a primary-phase tokenizer: the model reads fewer levels
        raise ConfigError(f"the tokenizer has L={levels} trained level(s) but stage2.model.num_residual_levels="
                          f"{model_cfg.num_residual_levels}: set stage2.model.num_residual_levels={levels - 1}")
    if bad:
        have = " ".join(f"stage2.model.{k}={getattr(model_cfg, k)}" for k in bad)
        raise ConfigError(f"the trained tokenizer ({h} x {w} cells, K_1={t.codebook_size}, L={levels}) is not the "
                          f"one the config describes ({have}): set tokenizer.* (and bev.grid) to the trained "
                          "tokenizer's, from which the world model's sizes follow")
    if h != w and (model_cfg.persistence_shifts != (0,) or model_cfg.persistence_gate):
        raise ConfigError(f"stage2.model.persistence_shifts / persistence_gate read the map as a square grid; the "
                          f"tokenizer's is {h} x {w}: set persistence_shifts=[0] and persistence_gate=false")


def freeze_unfed_parts(model: TPSDriveModel) -> list[str]:
    """Freeze the vision tower when the prompt has no cameras; returns the names frozen."""
    if model.config.prompt.cameras:
        return []
    names = [n for n, p in model.named_parameters() if p.requires_grad and f"{VISUAL}." in n]
    for n, p in model.named_parameters():
        if n in names:
            p.requires_grad_(False)
    return names


def build_model(cfg: TPSDriveConfig, samples: SFTSamples) -> TPSDriveModel:
    """The Stage-2 model of the config (deterministic initialisation), normaliser (and the persistence
    prior's start) fitted on `samples`."""
    model = TPSDriveModel(cfg.stage2.model)
    freeze_unfed_parts(model)
    n, cells = len(samples.current_codes), samples.current_codes[0].size  # M, N = H' W'
    levels = samples.future_codes.shape[1] - 1  # L - 1: 0 for a primary-only tokenizer (Table 4's first rows)
    model.fit_persistence_prior(torch.from_numpy(samples.current_codes.reshape(n, cells)).long(),  # (M, N)
                                torch.from_numpy(samples.future_codes[:, 0].reshape(n, cells)).long(),  # (M, N)
                                torch.from_numpy(samples.current_residual_codes.reshape(n, levels, cells)).long(),
                                torch.from_numpy(samples.future_codes[:, 1:].reshape(n, levels, cells)).long())
    return model.fit_planner_normalizer(torch.from_numpy(samples.trajectory),  # (M, 8, 3)
                                        torch.from_numpy(samples.kinematics),  # (M, 5)
                                        torch.from_numpy(samples.command),  # (M,)
                                        torch.from_numpy(samples.trajectory_valid))  # (M, 8)


def sft_samples(cfg: TPSDriveConfig, reader, tokenizer_dir: str | Path, cache_dir: str | Path,
                progress: bool = True) -> tuple[SFTSamples, str]:
    """(the cached training samples of `reader`, the tokenizer's SHA-256); encodes on the main process first."""
    from accelerate import PartialState

    tokenizer = AgentCentricTokenizer.from_pretrained(str(resolve_tokenizer_dir(tokenizer_dir)))
    check_code_sizes(cfg.stage2.model, tokenizer)
    tok_hash = state_sha256(tokenizer.state_dict())
    from ..data.scene.rules import RULES_VERSION, RuleLabeler

    labeler = RuleLabeler()
    # the data by content (`NuScenesReader.fingerprint`), not by path: a moved dataset keeps its cache, another world
    # generated into the same directory does not
    key = {"tokenizer_sha256": tok_hash, "dataset_sha256": reader.fingerprint, "version": reader.version,
           "delta_keyframes": reader.delta_keyframes, "bev": to_dict(cfg.bev), "data_seed": cfg.data.seed,
           "map_radius_m": cfg.data.map_radius_m, "labeler": to_dict(labeler.config), "labeler_rules": RULES_VERSION}
    state = PartialState(cpu=not torch.cuda.is_available())
    with state.main_process_first():  # the main process encodes and writes the cache, the others read it
        samples, _ = load_or_encode(reader, tokenizer, cache_dir, key, labeler=labeler,
                                    batch_size=cfg.stage2.encode_batch_size, progress=progress and state.is_main_process)
    return samples, tok_hash


def train_sft(cfg: TPSDriveConfig, data, tokenizer_dir: str | Path, out: str | Path, resume: bool = True,
              progress: bool = True, stop_at: int | None = None, image_reader=None,
              detector_dir: str | Path | None = None, head_dir: str | Path | None = None) -> TPSDriveModel:
    """Train Stage 2; saves `<out>/model` and returns the model (on the CPU, eval mode).

    data: a NuScenesReader of the training split (encoded + cached under `<out>/sft_cache`), or
        ready SFTSamples (e.g. a subset; then `image_reader` supplies cameras if the prompt has any).
    tokenizer_dir: the Stage-1 (phase residual) output dir, or its `tokenizer/` dir.
    detector_dir / head_dir: the frozen Stage-0 detector and the head fine-tuned on decoded
        features that inference should detect forecast boxes with; recorded in run_config.json
        (`TPSDrive.from_pretrained` reads them). Must exist when given.
    """
    out = Path(out)
    s2 = cfg.stage2
    tokenizer_dir = resolve_tokenizer_dir(tokenizer_dir)
    # -- setup: samples, model, dataset --------------------------------------------------------
    if isinstance(data, SFTSamples):
        samples = data
        tokenizer = AgentCentricTokenizer.from_pretrained(str(tokenizer_dir))
        check_code_sizes(s2.model, tokenizer)
        tok_hash = state_sha256(tokenizer.state_dict())
    else:
        samples, tok_hash = sft_samples(cfg, data, tokenizer_dir, out / CACHE_DIR, progress)
        image_reader = image_reader or data
    if samples.future_codes.shape[1] - 1 != s2.model.num_residual_levels:
        raise ConfigError(f"the samples hold {samples.future_codes.shape[1]} code levels, stage2.model."
                          f"num_residual_levels={s2.model.num_residual_levels}")
    if s2.model.motion_inputs:  # the model's motion values m (the planes as cached, or the CAN-bus kinematics)
        samples = with_motion_source(samples, s2.model.motion_source)
    model = build_model(cfg, samples)
    dataset = SFTDataset(samples, model.builder, image_reader if s2.model.prompt.cameras else None)
    # the planner's own schedule is not part of the SFT resume check (it runs after the SFT steps)
    stage2 = {k: v for k, v in to_dict(s2).items() if k != "planner_fit"}
    run_config = {"stage": "sft", "upstream_sha256": tok_hash, "samples": len(samples), "data": to_dict(cfg.data),
                  "bev": to_dict(cfg.bev), "stage2": stage2, **dataset_record(data)}
    for key, d in (("detector_dir", detector_dir), ("head_dir", head_dir)):
        if d is not None:
            if not Path(d).is_dir():
                raise FileNotFoundError(f"{key}={d}: no such directory (a saved detection head was expected)")
            run_config[key] = str(Path(d).resolve())
    read = None if isinstance(data, SFTSamples) else str(Path(data.dataroot).resolve())
    _write_run_config(out, run_config, tokenizer_dir, read, s2.planner_fit)
    # -- train ---------------------------------------------------------------------------------
    log = ScalarLog(out)
    save = lambda ckpt: model.save_pretrained(out / MODEL_DIR)  # noqa: E731
    try:
        # with a planner fit the model is exported after it (an export with the unfitted planner would look final)
        logs = train(model, dataset, s2, out, run_config, collate=dataset.collate, resume=resume, progress=progress,
                     stop_at=stop_at, on_log=log, on_save=None if s2.planner_fit is not None else save,
                     data_source=read, export=out / MODEL_DIR)
    finally:
        log.close()
    if s2.planner_fit is not None and logs and logs[-1]["step"] + 1 >= s2.steps:
        # the detached planner to convergence on cached conditions of the trained VLM (planner_fit.py)
        fit_planner(model, dataset, s2.planner_fit, out / PLANNER_FIT_DIR, progress=progress, on_save=save,
                    resume=resume, export=out / MODEL_DIR)
    # -- save: done by the last train() call (on_save), once its run is finished -------------------
    return model.eval()


def _write_run_config(out: Path, run_config: dict, tokenizer_dir: Path, dataroot_read: str | None,
                      planner_fit=None) -> None:
    """run_config.json: the run config plus where it came from (the tokenizer; the dataroot the reader read,
    which data.dataroot leaves empty when a caller such as the demo passes it) and the planner's own
    schedule (stage2.planner_fit); these are not part of the SFT resume check."""
    from accelerate import PartialState

    if PartialState().is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        doc = {"tokenizer_dir": str(tokenizer_dir.resolve()), **run_config}
        doc.update(relative_dirs(doc, out))
        if dataroot_read is not None:
            doc[DATAROOT_READ] = dataroot_read
        if planner_fit is not None:
            doc["planner_fit"] = to_dict(planner_fit)
        (out / RUN_CONFIG).write_text(json.dumps(doc, indent=1))
