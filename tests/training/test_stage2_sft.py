"""Stage 2 (SFT) end to end on the session world: 2-step CLI run, exact resume, loss falls, 2 processes = 1.

A tiny random-initialised Stage-1 tokenizer (32 x 32 BEV -> 4 x 4 cells, 3 levels of 16 codes)
stands in for a trained one; the backbone is the smallest tiny Qwen3.5-VL, without cameras.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing in here may download
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tiny_tpsdrive import SFT_SPLIT as SPLIT, SFT_STEPS as STEPS, SFT_TINY as TINY, sets
from tpsdrive.cli import main
from tpsdrive.config import ConfigError, load_config
from tpsdrive.data.sft_dataset import SFTDataset, SFTSamples
from tpsdrive.fileio import read_safetensors
from tpsdrive.keys import (
    OUT_L_MARKERS,
    OUT_L_PLAN,
    OUT_L_SCENE,
    OUT_L_WORLD,
    OUT_LOSS,
    RESIDUAL_CODES,
    TRAJECTORY,
    TRAJECTORY_VALID,
    WORLD_POSITIONS,
)
from tpsdrive.training.checkpoint import load_checkpoint
from tpsdrive.training.loop import LAST, StepBatchSampler
from tpsdrive.vlm.model import TPSDriveModel



pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: tiny models, one intra-op thread


@pytest.fixture(scope="module")
def cfg():
    return load_config(None, TINY + STEPS)


@pytest.fixture(scope="module")
def tok_dir(cfg, tmp_path_factory) -> Path:
    from tpsdrive.tokenizer.model import AgentCentricTokenizer

    d = tmp_path_factory.mktemp("stage1")
    torch.manual_seed(0)
    # random init in the residual phase (all L levels trained, as after Stage 1): no Stage 1 needed
    AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").save_pretrained(str(d / "tokenizer"))
    return d


@pytest.fixture(scope="module")
def samples(world, cfg, tok_dir, tmp_path_factory) -> SFTSamples:
    from tpsdrive.data.datasets import make_reader
    from tpsdrive.training.stage2_sft import sft_samples

    cache = tmp_path_factory.mktemp("sft_cache")
    return sft_samples(cfg, make_reader(cfg, world.dataroot, SPLIT), tok_dir, cache, progress=False)[0]


def losses(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_samples_hold_the_supervision(samples, cfg):
    m = len(samples)
    assert m == 4 * 39, "every keyframe with one 0.5 s later"
    assert samples.current_codes.shape == (m, 4, 4) and samples.future_codes.shape == (m, 3, 4, 4)
    assert samples.current_codes.max() < 16 and samples.future_codes.max() < 16
    assert samples.trajectory.shape == (m, 8, 3) and samples.trajectory_valid.shape == (m, 8)
    # consecutive keyframes of a scene: the future codes of t are the current codes of t + 1
    i = next(i for i in range(m - 1) if samples.reader_index[i + 1] == samples.reader_index[i] + 1)
    assert (samples.future_codes[i, 0] == samples.current_codes[i + 1]).all()
    assert samples.current_residual_codes.shape == (m, 2, 4, 4)  # B_t's residual levels: the t + 1 sample's future
    assert (samples.future_codes[i, 1:] == samples.current_residual_codes[i + 1]).all()
    model = TPSDriveModel(cfg.stage2.model)
    data = SFTDataset(samples, model.builder)
    batch = data.collate([data[0], data[1]])
    assert batch[RESIDUAL_CODES].shape == (2, 2, 16) and batch[TRAJECTORY].shape == (2, 8, 3)
    assert torch.equal(batch["current_residual_codes"][1], torch.from_numpy(samples.current_residual_codes[1].reshape(2, 16)))
    assert batch[TRAJECTORY_VALID].dtype == torch.bool and batch[WORLD_POSITIONS].shape == (2, 16)
    struct, codes = model.builder.parse(batch["input_ids"][0])
    assert model.builder.scene_text(struct) == samples.scene_texts[0]
    assert codes.tolist() == samples.future_codes[0, 0].reshape(-1).tolist()


def test_cli_two_steps_then_a_loadable_model(world, cfg, tok_dir, tmp_path, monkeypatch):
    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.pretrained import state_sha256 as _state_hash
    from tpsdrive.training.stage2_sft import MODEL_DIR, RUN_CONFIG, build_model

    out = tmp_path / "s2"
    args = ["train", "sft", "--tokenizer", str(tok_dir), "--out", str(out), "--dataroot", world.dataroot,
            *sets(TINY + STEPS)]
    assert main(args) == 0
    logs = losses(out)
    assert len(logs) == 2
    for r in logs:
        for k in (OUT_LOSS, OUT_L_SCENE, OUT_L_WORLD, OUT_L_PLAN, OUT_L_MARKERS):
            assert torch.isfinite(torch.tensor(r[k])) and r[k] > 0, (k, r)
    scalars = (out / "scalars.jsonl").read_text().splitlines() if (out / "scalars.jsonl").exists() else None
    assert scalars is not None or (out / "tensorboard").is_dir()

    run_config = json.loads((out / RUN_CONFIG).read_text())
    tok = AgentCentricTokenizer.from_pretrained(str(tok_dir / "tokenizer"))
    assert run_config["upstream_sha256"] == _state_hash(tok.state_dict())
    assert run_config["tokenizer_dir"] == str((tok_dir / "tokenizer").resolve())

    # trained parts moved, frozen parts bit-identical to the (deterministic) initialisation
    from tpsdrive.data.sft_dataset import SFTSamples as S

    cache = next((out / "sft_cache").iterdir())
    init = build_model(cfg, S.load(cache))
    trained = TPSDriveModel.from_pretrained(out / MODEL_DIR)
    got = dict(trained.named_parameters())
    frozen = [n for n, p in init.named_parameters() if not p.requires_grad]
    trainable = [n for n, p in init.named_parameters() if p.requires_grad]
    assert frozen and trainable
    assert all(torch.equal(got[n], p) for n, p in init.named_parameters() if n in frozen)
    unchanged = [n for n, p in init.named_parameters() if n in trainable and torch.equal(got[n], p)]
    assert not unchanged, unchanged[:5]
    assert torch.equal(trained.planner.normalizer.data_max, init.planner.normalizer.data_max)

    # the checkpoint loads into a fresh model; a second run reads the cache instead of encoding
    model_state, _, state, _ = load_checkpoint(out / LAST)
    assert state["step"] == 2
    fresh = build_model(cfg, S.load(cache))
    fresh.load_state_dict(model_state)
    import tpsdrive.data.sft_dataset as sft

    monkeypatch.setattr(sft, "encode_split", lambda *a, **k: pytest.fail("the cached samples were encoded again"))
    assert main(args) == 0  # resumes at step 2 = steps: nothing to do, the cache is read


def test_resume_reproduces_the_losses(samples, cfg, tok_dir, tmp_path):
    from tpsdrive.training.stage2_sft import train_sft

    data = samples.subset(range(0, len(samples), 4))
    c = dataclasses.replace(cfg, stage2=dataclasses.replace(cfg.stage2, steps=4, save_every=1))
    train_sft(c, data, tok_dir, tmp_path / "full", progress=False)
    train_sft(c, data, tok_dir, tmp_path / "resumed", progress=False, stop_at=2)  # interrupted after step 2
    assert load_checkpoint(tmp_path / "resumed" / LAST)[2]["step"] == 2
    train_sft(c, data, tok_dir, tmp_path / "resumed", progress=False)
    assert losses(tmp_path / "resumed") == losses(tmp_path / "full")  # bit-identical, diffusion noise included
    assert len(losses(tmp_path / "full")) == 4


def test_loss_falls_on_a_fixed_batch(samples, cfg, tok_dir, tmp_path):
    from tpsdrive.training.stage2_sft import train_sft

    data = samples.subset([3, 50])  # two samples, batch 2: every step sees the same batch
    c = dataclasses.replace(cfg, stage2=dataclasses.replace(cfg.stage2, steps=30, lr=1e-2, log_every=30))
    train_sft(c, data, tok_dir, tmp_path / "fixed", progress=False)
    logs = losses(tmp_path / "fixed")
    first, last = logs[0], logs[-1]
    assert last[OUT_LOSS] < 0.5 * first[OUT_LOSS], (first, last)
    assert last[OUT_L_WORLD] < 0.5 * first[OUT_L_WORLD]
    assert last[OUT_L_MARKERS] < 0.2 * first[OUT_L_MARKERS]


def test_code_sizes_follow_the_tokenizer_and_must_match_the_trained_one(samples, cfg, tok_dir, tmp_path):
    from tpsdrive.training.stage2_sft import train_sft

    m = cfg.stage2.model  # derived from the tokenizer config: 16 codes, 4 x 4 cells, L - 1 = 2
    assert (m.num_codes, m.num_cells, m.num_residual_levels, m.residual_codebook_size) == (16, 16, 2, 16)
    with pytest.raises(ValueError, match="stage2.model.num_cells=625 differs from the tokenizer's 16"):
        dataclasses.replace(cfg, stage2=dataclasses.replace(cfg.stage2, model=dataclasses.replace(m, num_cells=625)))
    with pytest.raises(ValueError, match="num_residual_levels=3 exceeds the tokenizer's L - 1 = 2"):
        dataclasses.replace(cfg, stage2=dataclasses.replace(cfg.stage2, model=dataclasses.replace(m, num_residual_levels=3)))
    # a config whose tokenizer is not the trained one: refused before training, naming the trained sizes
    other = dataclasses.replace(cfg, tokenizer=dataclasses.replace(cfg.tokenizer, codebook_size=32),
                                stage2=dataclasses.replace(cfg.stage2, model=dataclasses.replace(m, num_codes=0)))
    assert other.stage2.model.num_codes == 32
    with pytest.raises(ConfigError, match="K_1=16"):
        train_sft(other, samples, tok_dir, tmp_path / "bad", progress=False)


def test_two_processes_equal_one_with_two_micro_batches(world, samples, cfg, tok_dir, tmp_path):
    """torchrun, 2 CPU processes (gloo), global batch 4 == 1 process, 2 micro-batches of 2: same data parts.

    About 25 s on 2 busy cores (two interpreters start, each builds the reader and the model).
    """
    from safetensors.torch import load_file

    import tpsdrive.training.stage2_sft as stage2

    common = ["train", "sft", "--tokenizer", str(tok_dir), "--dataroot", world.dataroot,
              *sets(TINY + STEPS + ["stage2.steps=3", "stage2.batch_size=4"])]
    dump = tmp_path / "dump"
    worker = Path(__file__).parents[1] / "sft_ddp_worker.py"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[2] / "src"),
                                                        os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(worker), str(dump), "--", *common, "--out", str(tmp_path / "two")],
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads((dump / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["world"] for r in ranks] == [2, 2] and all(r["code"] == 0 for r in ranks)
    n = len(samples)
    sampler = StepBatchSampler(n, 4, 3, seed=cfg.stage2.seed)
    for step in range(3):
        a, b = (ranks[r]["indices"][2 * step:2 * step + 2] for r in range(2))
        assert not set(a) & set(b), "ranks see disjoint shards"
        assert sorted(a + b) == sorted(sampler.batch(step))
    w0, w1 = (load_file(str(dump / f"rank{r}.safetensors")) for r in range(2))
    assert w0.keys() == w1.keys() and all(torch.equal(w0[k], w1[k]) for k in w0), "ranks end with identical weights"

    models = []
    train_sft = stage2.train_sft
    stage2.train_sft = lambda *a, **k: models.append(train_sft(*a, **k)) or models[-1]
    try:
        assert main([*common, "--out", str(tmp_path / "one"), "--set", "stage2.grad_accum_steps=2"]) == 0
    finally:
        stage2.train_sft = train_sft
    one = {name: p.detach() for name, p in models[0].named_parameters()}
    assert one.keys() == w0.keys()
    for k in one:
        torch.testing.assert_close(one[k], w0[k], rtol=1e-5, atol=1e-6, msg=k)
    for a, b in zip(losses(tmp_path / "one"), losses(tmp_path / "two")):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-5), k


def test_condition_segments_read_packed_and_decoded_layouts(cfg):
    """f_t rows: SFT batches pack [world, scene, action] and pad at the end; a decode pads inside the scene span."""
    from tpsdrive.planner import SEGMENT_ACTION as A, SEGMENT_SCENE as S, SEGMENT_WORLD as W

    model = TPSDriveModel(cfg.stage2.model)
    n, a = cfg.stage2.model.num_cells, len(model.action_ids)
    packed = torch.zeros(2, n + 4 + a, dtype=torch.bool)
    packed[0], packed[1, :n + 2 + a] = True, True  # scene spans of 4 and 2 states
    decoded = packed.clone()
    decoded[1] = torch.cat([torch.ones(n + 2), torch.zeros(2), torch.ones(a)]).bool()
    want0 = [W] * n + [S] * 4 + [A] * a
    assert model.condition_segments(packed).tolist() == [want0, [W] * n + [S] * 2 + [A] * a + [S] * 2]
    assert model.condition_segments(decoded).tolist() == [want0, [W] * n + [S] * 4 + [A] * a]


def test_condition_subset_spreads_evenly_over_the_split():
    from tpsdrive.training.configuration import PlannerFitConfig
    from tpsdrive.training.planner_fit import condition_subset

    assert condition_subset(10, 0) == condition_subset(10, 10) == condition_subset(10, 99) == list(range(10))
    assert condition_subset(10, 4) == [0, 3, 6, 9] and condition_subset(10, 1) == [0]
    assert condition_subset(1248, 640)[-1] == 1247 and len(condition_subset(1248, 640)) == 640
    with pytest.raises(ValueError, match="max_conditions=-1"):
        PlannerFitConfig(max_conditions=-1)


def test_planner_fit_on_decoded_conditions(samples, cfg, tok_dir, tmp_path, monkeypatch):
    """After the SFT steps the planner trains on cached decoded f_t: its loss falls, model/ holds the fitted
    planner, and a second call reads the cache and the finished fit instead of recomputing them."""
    import tpsdrive.training.planner_fit as pf
    from tpsdrive.training.stage2_sft import MODEL_DIR, PLANNER_FIT_DIR, train_sft

    data = samples.subset(range(0, len(samples), 10))  # 16 samples
    fit = pf.PlannerFitConfig(steps=40, batch_size=8, lr=3e-3, warmup_steps=0, log_every=40, decode_batch_size=8)
    c = dataclasses.replace(cfg, stage2=dataclasses.replace(cfg.stage2, steps=2, planner_fit=fit))
    sft_only = train_sft(dataclasses.replace(c, stage2=dataclasses.replace(c.stage2, planner_fit=None)), data,
                         tok_dir, tmp_path / "sft_only", progress=False)
    model = train_sft(c, data, tok_dir, tmp_path / "s2", progress=False)
    logs = losses(tmp_path / "s2" / PLANNER_FIT_DIR)
    assert len(logs) == 40
    first, last = (sum(r["loss"] for r in part) / 8 for part in (logs[:8], logs[-8:]))
    assert last < 0.7 * first, (first, last)
    saved = TPSDriveModel.from_pretrained(tmp_path / "s2" / MODEL_DIR)
    for (name, p), q, r in zip(saved.planner.named_parameters(), model.planner.parameters(),
                               sft_only.planner.parameters()):
        assert torch.equal(p, q), name
    assert any(not torch.equal(q, r) for q, r in zip(model.planner.parameters(), sft_only.planner.parameters()))
    # the backbone is untouched by the fit: equal to the SFT-only run's
    for (name, p), q in zip(model.backbone.named_parameters(), sft_only.backbone.parameters()):
        assert torch.equal(p, q), name
    cache = read_safetensors(tmp_path / "s2" / PLANNER_FIT_DIR / pf.CACHE_NAME)
    assert cache[pf.COND].shape[0] == 16 and cache[pf.COND].shape[1] >= cfg.stage2.model.num_cells
    # max_conditions: only that many evenly spaced samples are decoded and cached, under their own cache key
    from tpsdrive.data.sft_dataset import SFTDataset

    sub = dataclasses.replace(fit, steps=2, max_conditions=5)
    import copy

    pf.fit_planner(copy.deepcopy(model), SFTDataset(data, model.builder), sub, tmp_path / "sub", progress=False)
    assert read_safetensors(tmp_path / "sub" / pf.CACHE_NAME)[pf.COND].shape[0] == 5
    assert json.loads((tmp_path / "sub" / "conditions.json").read_text())["key"] != json.loads(
        (tmp_path / "s2" / PLANNER_FIT_DIR / "conditions.json").read_text())["key"]
    monkeypatch.setattr(pf, "condition_cache", lambda *a, **k: pytest.fail("the cached conditions were recomputed"))
    again = train_sft(c, data, tok_dir, tmp_path / "s2", progress=False)
    assert all(torch.equal(p, q) for p, q in zip(again.planner.parameters(), model.planner.parameters()))
    monkeypatch.undo()
    # raising stage2.steps extends the SFT: the old model/ is removed while it trains, the conditions of the new
    # VLM are decoded again and the planner fitted again on them, and model/ then holds the extended VLM + new fit
    longer = dataclasses.replace(c, stage2=dataclasses.replace(c.stage2, steps=3))
    extended = train_sft(longer, data, tok_dir, tmp_path / "s2", progress=False)
    assert len(losses(tmp_path / "s2")) == 3
    saved = TPSDriveModel.from_pretrained(tmp_path / "s2" / MODEL_DIR)
    for (name, p), q in zip(saved.state_dict().items(), extended.state_dict().values()):
        assert torch.equal(p, q), name
    assert any(not torch.equal(p, q) for p, q in zip(extended.backbone.parameters(), model.backbone.parameters()))
    assert any(not torch.equal(p, q) for p, q in zip(extended.planner.parameters(), model.planner.parameters()))


def test_planner_fit_fits_the_condition_prior_on_the_cache_and_saves_it(samples, cfg, tok_dir, tmp_path):
    """planner.prior='condition': zero through the SFT steps, fitted in closed form on the planner fit's cached
    conditions (recorded), saved with model/, and a plan of the saved model reads it."""
    import tpsdrive.training.planner_fit as pf
    from tpsdrive.training.stage2_sft import MODEL_DIR, PLANNER_FIT_DIR, train_sft

    data = samples.subset(range(0, len(samples), 10))  # 16 samples
    m = cfg.stage2.model
    fit = pf.PlannerFitConfig(steps=4, batch_size=8, warmup_steps=0, log_every=4, decode_batch_size=8)
    c = dataclasses.replace(cfg, stage2=dataclasses.replace(cfg.stage2, steps=2, planner_fit=fit, model=dataclasses.replace(
        m, planner=dataclasses.replace(m.planner, prior="condition"))))
    model = train_sft(c, data, tok_dir, tmp_path / "s2", progress=False)
    record = json.loads((tmp_path / "s2" / PLANNER_FIT_DIR / pf.PRIOR_NAME).read_text())
    assert record["n"] == 16 and len(record["cv_l2_m"]) == m.planner.horizon
    weight = model.planner.prior_condition.weight
    assert weight.abs().sum() > 0
    saved = TPSDriveModel.from_pretrained(tmp_path / "s2" / MODEL_DIR)
    assert torch.equal(saved.planner.prior_condition.weight, weight)


@pytest.mark.parametrize("residual_levels", [0, 2])
def test_build_model_fits_the_persistence_prior_for_primary_only_and_residual_tokenizers(residual_levels):
    """Table 4's recon-only / task-guided rows train Stage 2 on a primary-only tokenizer (L - 1 = 0): the prior's
    fit reshaped (M, 0, -1), which numpy refuses ("cannot reshape array of size 0")."""
    import numpy as np

    from tiny_tpsdrive import tiny_config
    from tpsdrive.training.stage2_sft import build_model

    cfg = tiny_config([f"stage2.model.num_residual_levels={residual_levels}", "stage2.model.persistence_prior=true"])
    m, rng = 6, np.random.default_rng(0)
    future = rng.integers(0, 16, (m, 1 + residual_levels, 4, 4))
    samples = SFTSamples(tokens=[f"t{i}" for i in range(m)], current_codes=future[:, 0].copy(),  # every code persists
                         current_residual_codes=future[:, 1:].copy(), current_motion=np.zeros((m, 0), np.float32),
                         future_codes=future,
                         scene_texts=[""] * m, command=np.zeros(m, np.int64), kinematics=np.zeros((m, 5), np.float32),
                         kinematics_source=["can_bus"] * m,
                         trajectory=np.cumsum(np.ones((m, 8, 3), np.float32), 1), trajectory_valid=np.ones((m, 8), bool),
                         reader_index=np.arange(m))
    model = build_model(cfg, samples)
    assert model.persistence is not None
    assert (model.residual_persistence is not None) == (residual_levels > 0)
