"""The TPS-Drive sequence (tpsdrive.vlm.prompt) and the Stage-2 model's losses (tpsdrive.vlm.model)."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing in here may download
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import copy
import dataclasses
import math
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tiny_tpsdrive import TINY_VLM
from tpsdrive.data.scene.template import SceneTemplate, TEMPLATE_FIELDS
from tpsdrive.keys import (
    COMMAND,
    COND_MASK,
    COND_POSITIONS,
    IMAGE_GRID_THW,
    INPUT_IDS,
    LABELS,
    OUT_L_MARKERS,
    OUT_L_PLAN,
    OUT_L_SCENE,
    OUT_L_WORLD,
    OUT_L_WORLD_PRIMARY,
    OUT_L_WORLD_RESIDUAL,
    OUT_LOSS,
    PIXEL_VALUES,
    PREFIX_LEN,
    SCENE_POSITIONS,
    WORLD_POSITIONS,
)
from tpsdrive.planner import PlannerConfig
from tpsdrive.types import EgoKinematics
from tpsdrive.vlm import LoRASettings, VLMConfig
from tpsdrive.vlm.model import TPSDriveModel, WorldModelConfig
from tpsdrive.vlm.prompt import IGNORE_INDEX, PromptConfig, SequenceBuilder, SequenceParseError

# The smallest tiny backbone (as in test_vlm_backbone.py): builds in well under a second.
SMALL = TINY_VLM  # configs/tiny.yaml's backbone
K = 64  # primary codes
N = 16  # cells (4 x 4)
LEVELS = 2  # residual levels L - 1
K_RES = 16  # entries of each residual codebook
HORIZON = 8
TEMPLATE = SceneTemplate()


def model_cfg(**kw) -> WorldModelConfig:
    prompt = kw.pop("prompt", PromptConfig(cameras=()))
    return WorldModelConfig(
        vlm=VLMConfig(tiny=SMALL, lora=LoRASettings(r=4, alpha=8.0, dropout=0.0)), prompt=prompt,
        planner=PlannerConfig(cond_dim=SMALL.hidden_size, d_model=32, n_layers=1, n_heads=2, ffn_mult=2, dropout=0.0,
                              num_train_timesteps=20, num_inference_steps=4),
        num_codes=K, num_cells=N, num_residual_levels=LEVELS, residual_codebook_size=K_RES, **kw)


@pytest.fixture(scope="module")
def base_model() -> TPSDriveModel:
    torch.manual_seed(0)
    return TPSDriveModel(model_cfg())


def fresh(model: TPSDriveModel) -> TPSDriveModel:
    return copy.deepcopy(model)


def random_struct(rng: np.random.Generator):
    text = "; ".join(f"{f.key}: {rng.choice(TEMPLATE.field_values(f.key))}" for f in TEMPLATE_FIELDS)
    return TEMPLATE.parse(text)


def random_kinematics(rng: np.random.Generator) -> EgoKinematics:
    return EgoKinematics(velocity=rng.normal(0, 5, 2), acceleration=rng.normal(0, 1, 2), yaw_rate=float(rng.normal(0, .1)),
                         source="can_bus")


def residual_of(codes: torch.Tensor) -> torch.Tensor:
    """(B, N) primary codes -> (B, L-1, N) residual targets that are a function of the code at the same cell."""
    return torch.stack([(codes * (level + 1) + level) % K_RES for level in range(LEVELS)], dim=1)


def make_batch(model: TPSDriveModel, seed: int, batch_size: int = 4, residual=None, images=None, code_high: int = K):
    """A collated batch of random samples: codes in [0, code_high), scene structs, commands, trajectories.

    Returns (batch, (B, N) future codes).
    """
    rng = np.random.default_rng(seed)
    seqs, futures = [], []
    for _ in range(batch_size):
        current = torch.as_tensor(rng.integers(0, code_high, (4, 4)))
        future = torch.as_tensor(rng.integers(0, code_high, N))
        seqs.append(model.builder.build(images, current, int(rng.integers(0, 3)), random_kinematics(rng),
                                        random_struct(rng), future))
        futures.append(future)
    futures = torch.stack(futures)  # (B, N)
    res = residual_of(futures) if residual is None else residual(futures)
    t = torch.arange(1, HORIZON + 1, dtype=torch.float32) * 0.5
    speed = torch.as_tensor(rng.uniform(2, 10, (batch_size, 1)), dtype=torch.float32)
    curv = torch.as_tensor(rng.uniform(-0.05, 0.05, (batch_size, 1)), dtype=torch.float32)
    x, y = speed * t, curv * (speed * t) ** 2
    traj = torch.stack([x, y, torch.atan2(2 * curv * x, torch.ones_like(x))], dim=-1)  # (B, 8, 3)
    return model.builder.collate(seqs, residual_codes=res, trajectory=traj), futures


def fit(model: TPSDriveModel) -> TPSDriveModel:
    batch, _ = make_batch(model, seed=1234, batch_size=16)
    return model.fit_planner_normalizer(batch["trajectory"])


# -- configuration ----------------------------------------------------------------------------

def test_config_errors_name_the_bad_value():
    with pytest.raises(ValueError, match=r"cameras=\('CAM_TOP',\)"):
        PromptConfig(cameras=("CAM_TOP",))
    with pytest.raises(ValueError, match=r"self.image_max_pixels=0"):
        PromptConfig(image_max_pixels=0)
    with pytest.raises(ValueError, match=r"self.primary_logits='vocab'"):
        model_cfg(primary_logits="vocab")
    with pytest.raises(ValueError, match=r"lambda_res=-1"):
        model_cfg(lambda_res=-1.0)
    with pytest.raises(ValueError, match=r"planner.cond_dim=2048 must equal .*hidden_size=64"):
        dataclasses.replace(model_cfg(), planner=PlannerConfig())
    # one detach switch: the model's overrides the planner's copy
    assert model_cfg(detach_planner_condition=False).planner.detach_condition is False


# -- the sequence -----------------------------------------------------------------------------

@pytest.mark.parametrize("ego_status", [False, True], ids=["base", "ego_status"])
def test_build_parse_round_trip_and_prefix(base_model, ego_status):
    bb = base_model.backbone
    builder = SequenceBuilder.from_backbone(bb, PromptConfig(cameras=(), ego_status=ego_status), num_cells=N)
    rng = np.random.default_rng(ego_status)
    for _ in range(150):
        struct, kin = random_struct(rng), random_kinematics(rng)
        current, future = rng.integers(0, K, (4, 4)), torch.as_tensor(rng.integers(0, K, N))
        command = int(rng.integers(0, 3))
        seq = builder.build(None, current, command, kin, struct, future)
        got_struct, got_codes = builder.parse(seq.input_ids)
        assert got_struct == struct and torch.equal(got_codes, future)
        # a generated continuation (everything after the prompt) parses the same
        cont_struct, cont_codes = builder.parse(seq.input_ids[seq.prefix_len:])
        assert cont_struct == struct and torch.equal(cont_codes, future)
        prefix = builder.build_prefix(None, current, command, kin)
        assert torch.equal(prefix.input_ids, seq.input_ids[:seq.prefix_len]) and prefix.prefix_len == seq.prefix_len
    text = bb.tokenizer.decode(seq.input_ids)
    assert ("Ego status: velocity (" in text) == ego_status
    assert "Navigation command: " in text and "<bev>" in text
    with pytest.raises(SequenceParseError, match="no </world>"):
        builder.parse(seq.input_ids[:seq.world_positions[-1]])
    with pytest.raises(SequenceParseError, match="16 codes"):
        SequenceBuilder.from_backbone(bb, PromptConfig(cameras=()), num_cells=N + 1).parse(seq.input_ids)
    with pytest.raises(SequenceParseError, match="scene span"):
        bad = seq.input_ids.clone()
        bad[seq.scene_span[0]] = bad[seq.scene_span[0] + 3]
        builder.parse(bad)
    if ego_status:
        with pytest.raises(ValueError, match="needs the ego kinematics"):
            builder.build(None, current, 0, None, struct, future)


@pytest.mark.parametrize("supervise_markers", [True, False])
def test_labels_and_index_tensors(base_model, supervise_markers):
    bb = base_model.backbone
    vocab, tok = bb.vocab, bb.tokenizer
    builder = SequenceBuilder.from_backbone(bb, PromptConfig(cameras=(), supervise_markers=supervise_markers,
                                                             action_prompt=" plan:"), num_cells=N)
    rng = np.random.default_rng(3)
    struct, future = random_struct(rng), torch.as_tensor(rng.integers(0, K, N))
    current = torch.as_tensor(rng.integers(0, K, N))
    seq = builder.build(None, current, 2, None, struct, future)
    ids, labels = seq.input_ids, seq.labels
    m = vocab.marker_id
    # the prompt ends with <scene>; the scene span is the rendered s_t; generation starts at it
    assert ids[seq.prefix_len - 1] == m("<scene>") and seq.scene_span[0] == seq.prefix_len
    assert tok.decode(ids[slice(*seq.scene_span)]) == TEMPLATE.render(struct)
    assert ids[seq.scene_span[1]] == m("</scene>")
    # world_positions hold the <bev_k> ids of the future codes, in raster order, inside <world> ... </world>
    assert torch.equal(ids[seq.world_positions], vocab.codes_to_ids(future))
    assert ids[seq.world_positions[0] - 1] == m("<world>") and ids[seq.world_positions[-1] + 1] == m("</world>")
    assert torch.equal(seq.world_positions, torch.arange(N) + seq.world_positions[0])
    # the current BEV is in the prompt, between <bev> and </bev>
    b_open = int((ids == m("<bev>")).nonzero())
    assert torch.equal(ids[b_open + 1:b_open + 1 + N], vocab.codes_to_ids(current)) and ids[b_open + 1 + N] == m("</bev>")
    # the action prompt: <action> then its text, at the end
    assert ids[seq.action_positions[0]] == m("<action>") and seq.action_positions[-1] == seq.length - 1
    assert tok.decode(ids[seq.action_positions[1:]]) == " plan:"
    # labels: -100 exactly outside scene span + world codes (+ markers), equal to the input there
    expected = set(range(*seq.scene_span)) | set(seq.world_positions.tolist())
    markers = set(seq.marker_positions.tolist())
    if supervise_markers:
        assert [int(ids[p]) for p in sorted(markers)] == [m(t) for t in ("</scene>", "<world>", "</world>", "<action>")]
        expected |= markers
    else:
        assert not markers
    supervised = set((labels != IGNORE_INDEX).nonzero().flatten().tolist())
    assert supervised == expected
    assert torch.equal(labels[sorted(expected)], ids[sorted(expected)])
    assert torch.equal(seq.cond_positions, torch.cat([seq.world_positions, torch.arange(*seq.scene_span),
                                                      seq.action_positions]))


def test_images_budget_and_token_counts(base_model):
    from PIL import Image

    bb = base_model.backbone
    proc = bb.processor
    cams = ("CAM_FRONT", "CAM_BACK")
    budget = 64 * 36
    builder = SequenceBuilder.from_backbone(bb, PromptConfig(cameras=cams, image_max_pixels=budget), num_cells=N)
    rng = np.random.default_rng(0)
    images = {c: (rng.random((144, 256, 3)) * 255).astype(np.uint8) for c in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_BACK")}
    struct, codes = random_struct(rng), torch.as_tensor(rng.integers(0, K, N))
    seq = builder.build(images, codes, 0, None, struct, codes)
    small = Image.fromarray(images["CAM_FRONT"]).resize((64, 36))
    per_image = proc.tokens_for_size(36, 64)
    assert proc.num_image_tokens(seq.image_grid_thw) == [per_image, per_image]
    assert int((seq.input_ids == proc.image_token_id).sum()) == 2 * per_image
    assert seq.pixel_values.shape[0] == int(seq.image_grid_thw.prod(1).sum())
    assert small.size[0] * small.size[1] <= budget
    counts = builder.count(N, [(36, 64)] * 2, scene=struct)
    assert counts["total"] == seq.length and counts["prompt"] == seq.prefix_len
    got_struct, got_codes = builder.parse(seq.input_ids)
    assert got_struct == struct and torch.equal(got_codes, codes)
    # images as a sequence in camera order give the same sequence; the wrong number is an error
    same = builder.build([images["CAM_FRONT"], images["CAM_BACK"]], codes, 0, None, struct, codes)
    assert torch.equal(same.input_ids, seq.input_ids) and torch.equal(same.pixel_values, seq.pixel_values)
    with pytest.raises(ValueError, match="1 images given for the 2 cameras"):
        builder.build([images["CAM_FRONT"]], codes, 0, None, struct, codes)
    # the model runs on a batch with images (the image reaches the hidden states of the world tokens)
    batch = builder.collate([seq, same], residual_codes=residual_of(torch.stack([codes, codes])),
                            trajectory=torch.zeros(2, HORIZON, 3))
    assert batch[IMAGE_GRID_THW].shape == (4, 3)
    model = fit(fresh(base_model)).eval()
    with torch.no_grad():
        out = model(batch, generator=torch.Generator().manual_seed(0))
        flipped = model({**batch, PIXEL_VALUES: batch[PIXEL_VALUES].flip(0)}, generator=torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) for v in out.values())
    assert out[OUT_L_WORLD_PRIMARY] != flipped[OUT_L_WORLD_PRIMARY]


def test_collate_padding_and_batch_equals_single(base_model):
    model = fit(fresh(base_model)).eval()
    builder = model.builder
    rng = np.random.default_rng(5)
    seqs = []
    for ego in (False, True):  # different lengths
        b = SequenceBuilder.from_backbone(model.backbone, PromptConfig(cameras=(), ego_status=ego), num_cells=N)
        seqs.append(b.build(None, rng.integers(0, K, N), 1, random_kinematics(rng), random_struct(rng),
                            rng.integers(0, K, N)))
    assert seqs[0].length != seqs[1].length
    for side in ("right", "left"):
        batch = builder.collate(seqs, padding_side=side)
        for i, s in enumerate(seqs):
            off = batch[INPUT_IDS].shape[1] - s.length if side == "left" else 0
            row = batch[INPUT_IDS][i]
            assert torch.equal(row[off:off + s.length], s.input_ids)
            assert torch.equal(batch[LABELS][i, off:off + s.length], s.labels)
            assert torch.equal(row[batch[WORLD_POSITIONS][i]], s.input_ids[s.world_positions])
            c = batch[COND_POSITIONS][i][batch[COND_MASK][i]]
            assert torch.equal(c, s.cond_positions + off)
            assert int(batch[PREFIX_LEN][i]) == s.prefix_len + off
        assert batch[COMMAND].tolist() == [1, 1]  # the command each prompt states: the planner's command input
    # masked == unpadded: the right-padded batch's per-sample losses average the single-sample ones
    futures = torch.stack([s.input_ids[s.world_positions] - model.backbone.vocab.bev_start for s in seqs])
    res = residual_of(futures)
    traj = torch.zeros(2, HORIZON, 3)
    with torch.no_grad():
        both = model(builder.collate(seqs, residual_codes=res, trajectory=traj), noise=torch.zeros(2, HORIZON, 4),
                     timesteps=torch.tensor([3, 3]))
        single = [model(builder.collate([s], residual_codes=res[i:i + 1], trajectory=traj[:1]),
                        noise=torch.zeros(1, HORIZON, 4), timesteps=torch.tensor([3])) for i, s in enumerate(seqs)]
    for key in (OUT_L_WORLD_PRIMARY, OUT_L_WORLD_RESIDUAL, OUT_L_MARKERS, OUT_L_PLAN):
        torch.testing.assert_close(both[key], (single[0][key] + single[1][key]) / 2, atol=2e-5, rtol=1e-5, msg=key)


# -- the losses -------------------------------------------------------------------------------

def test_losses_match_the_backbone_logits(base_model):
    """l_scene / l_world_primary equal the CE of the backbone's own (B, T, V) logits at the shifted positions."""
    model = fit(fresh(base_model)).eval()
    batch, futures = make_batch(model, seed=7, batch_size=2)
    vocab = model.backbone.vocab
    with torch.no_grad():
        out = model(batch)
        full = dataclasses.replace(model.config, primary_logits="full")
        model.config = full
        out_full = model(batch)
        logits = model.backbone(input_ids=batch[INPUT_IDS], attention_mask=batch["attention_mask"]).logits  # (B, T, V)
    world = batch[WORLD_POSITIONS]
    pred = logits.gather(1, (world - 1).unsqueeze(-1).expand(-1, -1, logits.shape[-1]))  # (B, N, V)
    ce_full = torch.nn.functional.cross_entropy(pred.reshape(-1, pred.shape[-1]), (futures + vocab.bev_start).reshape(-1))
    ce_spatial = torch.nn.functional.cross_entropy(pred[..., vocab.bev_start:vocab.bev_end].reshape(-1, K), futures.reshape(-1))
    torch.testing.assert_close(out[OUT_L_WORLD_PRIMARY], ce_spatial, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_full[OUT_L_WORLD_PRIMARY], ce_full, atol=1e-5, rtol=1e-5)
    assert ce_full > ce_spatial  # the full vocabulary spreads mass beyond the K rows
    scene = batch[SCENE_POSITIONS][batch["scene_mask"]]
    rows = batch["scene_mask"].nonzero()[:, 0]
    ce_scene = torch.nn.functional.cross_entropy(logits[rows, scene - 1], batch[LABELS][rows, scene])
    torch.testing.assert_close(out[OUT_L_SCENE], ce_scene, atol=1e-5, rtol=1e-5)
    assert set(out) == {OUT_LOSS, OUT_L_SCENE, OUT_L_WORLD, OUT_L_WORLD_PRIMARY, OUT_L_WORLD_RESIDUAL, OUT_L_PLAN,
                        OUT_L_MARKERS}
    torch.testing.assert_close(out[OUT_L_WORLD], out[OUT_L_WORLD_PRIMARY] + out[OUT_L_WORLD_RESIDUAL])
    # chance level at initialisation: about log K for each residual level
    assert abs(out[OUT_L_WORLD_RESIDUAL].item() / LEVELS - math.log(K_RES)) < 0.5


def _hidden_grads(model, batch, key):
    """Gradient of out[key] w.r.t. the backbone's (B, T, D) output hidden states, rows summed -> (B, T)."""
    captured = {}

    def hook(_module, _inputs, output):
        output.hidden_states.retain_grad()
        captured["h"] = output.hidden_states

    handle = model.backbone.register_forward_hook(hook)
    try:
        out = model(batch, generator=torch.Generator().manual_seed(0))
        out[key].backward()
    finally:
        handle.remove()
    return captured["h"].grad.abs().sum(-1)  # (B, T)


def test_gradients_flow_only_from_the_right_positions(base_model):
    """Residual heads read the state AT z(1)_n; the primary CE reads the state one position before it."""
    model = fit(fresh(base_model)).train()
    batch, _ = make_batch(model, seed=11, batch_size=2)
    world = batch[WORLD_POSITIONS]
    for key, positions in ((OUT_L_WORLD_RESIDUAL, world), (OUT_L_WORLD_PRIMARY, world - 1)):
        model.zero_grad()
        g = _hidden_grads(model, batch, key)
        want = torch.zeros_like(g, dtype=torch.bool)
        want.scatter_(1, positions, True)
        assert torch.equal(g > 0, want), key
    model.zero_grad()
    g = _hidden_grads(model, batch, OUT_L_SCENE)
    want = torch.zeros_like(g, dtype=torch.bool)
    for i in range(2):
        s = batch[SCENE_POSITIONS][i][batch["scene_mask"][i]]
        want[i, s - 1] = True
    assert torch.equal(g > 0, want)


def _train_residual_heads(model, train_batch, steps=12):
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(steps):
        opt.zero_grad()
        model(train_batch)[OUT_L_WORLD_RESIDUAL].backward()
        opt.step()


def test_residual_heads_learn_only_at_the_right_index(base_model, monkeypatch):
    """Targets z(l)_n = f(z(1)_n): learnable on held-out samples only from the state that has seen z(1)_n.

    Only L_world's residual term trains (backbone LoRA, token rows, heads). The state at the
    code has read z(1)_n, so g_l generalise to new samples; a head reading one position
    earlier (monkeypatched `residual_source_positions`, the shifted-index bug) sees only
    z(1)_{<n}, independent of z(1)_n here, and stays at chance on held-out samples.
    """
    cfg = model_cfg(lambda_plan=0.0, prompt=PromptConfig(cameras=(), chat_format=False, task_prompt="Drive."))
    results = {}
    for name, shift in (("right", 0), ("shifted", -1)):
        model = TPSDriveModel(cfg, backbone=copy.deepcopy(base_model.backbone)).train()
        if shift:
            monkeypatch.setattr(TPSDriveModel, "residual_source_positions", staticmethod(lambda p: p + shift))
        train, _ = make_batch(model, seed=100, batch_size=8, code_high=K_RES)  # every code seen ~8 times
        held_out, _ = make_batch(model, seed=200, batch_size=8, code_high=K_RES)
        train.pop("trajectory"), held_out.pop("trajectory")
        _train_residual_heads(model, train)
        with torch.no_grad():
            results[name] = model.eval()(held_out)[OUT_L_WORLD_RESIDUAL].item() / LEVELS
        monkeypatch.undo()
    chance = math.log(K_RES)
    print(f"held-out residual CE per level: right index {results['right']:.3f}, shifted {results['shifted']:.3f}, "
          f"chance {chance:.3f}")
    assert results["right"] < 0.5 * chance
    assert results["shifted"] > 0.9 * chance


def test_sft_loss_falls_on_a_fixed_batch(base_model):
    model = fit(fresh(base_model)).train()
    batch, _ = make_batch(model, seed=21, batch_size=2)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    history = []
    t0 = time.perf_counter()
    for step in range(30):
        opt.zero_grad()
        out = model(batch, generator=torch.Generator().manual_seed(step % 4))
        out[OUT_LOSS].backward()
        opt.step()
        history.append({k: round(v.item(), 3) for k, v in out.items()})
    first, last = history[0], history[-1]
    print(f"SFT 30 steps in {time.perf_counter() - t0:.1f} s\n first {first}\n last  {last}")
    assert last[OUT_LOSS] < 0.5 * first[OUT_LOSS]
    # The scene tokens are ordinary text tokens: their (tied) embedding / LM-head rows stay frozen
    # (only the new rows train) and the tiny random model's rows are small, so LoRA alone moves
    # their CE slowly (about 6.25 -> 5.9 here); the spatial tokens and markers train their rows.
    assert last[OUT_L_SCENE] < 0.97 * first[OUT_L_SCENE]
    assert last[OUT_L_WORLD] < 0.7 * first[OUT_L_WORLD]
    assert last[OUT_L_MARKERS] < 0.2 * first[OUT_L_MARKERS]


@pytest.mark.parametrize("detach", [True, False])
def test_detached_planner_gives_no_gradient_to_the_backbone(base_model, detach):
    cfg = model_cfg(detach_planner_condition=detach)
    model = fit(TPSDriveModel(cfg, backbone=copy.deepcopy(base_model.backbone))).train()
    assert model.planner.config.detach_condition is detach
    batch, _ = make_batch(model, seed=31, batch_size=2)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    out[OUT_L_PLAN].backward()
    backbone_grads = [p.grad for p in model.backbone.parameters() if p.requires_grad]
    assert backbone_grads
    touched = any(g is not None and bool(g.abs().sum() > 0) for g in backbone_grads)
    assert touched is (not detach)
    assert all(p.grad is not None for p in model.planner.parameters() if p.requires_grad)
    assert all(p.grad is None for p in model.residual_heads.parameters())


def test_save_load_round_trip_gives_identical_losses(base_model, tmp_path):
    model = fit(fresh(base_model)).train()
    batch, _ = make_batch(model, seed=41, batch_size=2)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    for step in range(2):  # move LoRA B, token rows, heads and planner off their initial values
        opt.zero_grad()
        model(batch, generator=torch.Generator().manual_seed(step))[OUT_LOSS].backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        ref = model(batch, generator=torch.Generator().manual_seed(9))
    model.save_pretrained(tmp_path / "tps")
    assert {p.name for p in (tmp_path / "tps").iterdir()} == {"world_model.json", "backbone", "residual_heads.safetensors",
                                                             "planner"}
    loaded = TPSDriveModel.from_pretrained(tmp_path / "tps")
    assert loaded.config == model.config
    assert not any(p.requires_grad for p in loaded.parameters())
    with torch.no_grad():
        got = loaded(batch, generator=torch.Generator().manual_seed(9))
    for key in ref:
        assert torch.equal(got[key], ref[key]), key
    again = TPSDriveModel.from_pretrained(tmp_path / "tps", trainable=True)
    n_trainable = sum(p.numel() for p in again.parameters() if p.requires_grad)
    assert n_trainable == sum(p.numel() for p in model.parameters() if p.requires_grad)


def test_ego_status_variant_feeds_the_planner_the_kinematics():
    """TPS-Drive*: prompt.ego_status sets planner.ego_dim = 5; L_plan then needs and reads EGO_STATUS."""
    from tpsdrive.keys import EGO_STATUS

    assert model_cfg().planner.ego_dim == 0
    cfg = model_cfg(prompt=PromptConfig(cameras=(), ego_status=True))
    assert cfg.planner.ego_dim == 5
    assert model_cfg(prompt=PromptConfig(cameras=(), ego_status=True), planner_ego_status=False).planner.ego_dim == 0
    torch.manual_seed(0)
    model = TPSDriveModel(cfg)
    batch, _ = make_batch(model, seed=3)
    ego = torch.randn(4, 5, generator=torch.Generator().manual_seed(0)) * 3
    model.fit_planner_normalizer(batch["trajectory"], ego)
    with pytest.raises(KeyError, match="ego_status"):
        model(batch)
    gen = torch.Generator().manual_seed(1)
    noise, steps = torch.randn(4, HORIZON, 4, generator=gen), torch.randint(0, 20, (4,), generator=gen)
    a = model({**batch, EGO_STATUS: ego}, noise=noise, timesteps=steps)[OUT_L_PLAN]
    b = model({**batch, EGO_STATUS: ego * 2}, noise=noise, timesteps=steps)[OUT_L_PLAN]
    assert torch.isfinite(a) and not torch.equal(a, b)


def test_planner_reads_the_command_each_prompt_states():
    """planner_command (default) sets planner.num_commands = 3; L_plan then reads COMMAND, which the
    collated batch carries from the prompts (a mismatching COMMAND changes the loss)."""
    from tpsdrive.keys import COMMAND

    assert model_cfg().planner.num_commands == 3
    assert model_cfg(planner_command=False).planner.num_commands == 0
    torch.manual_seed(0)
    model = TPSDriveModel(model_cfg())
    batch, _ = make_batch(model, seed=3)
    model.fit_planner_normalizer(batch["trajectory"])
    gen = torch.Generator().manual_seed(1)
    noise, steps = torch.randn(4, HORIZON, 4, generator=gen), torch.randint(0, 20, (4,), generator=gen)
    a = model(batch, noise=noise, timesteps=steps)[OUT_L_PLAN]
    b = model({**batch, COMMAND: (batch[COMMAND] + 1) % 3}, noise=noise, timesteps=steps)[OUT_L_PLAN]
    assert torch.isfinite(a) and not torch.equal(a, b)
    with pytest.raises(KeyError, match="command"):
        model({k: v for k, v in batch.items() if k != COMMAND}, noise=noise, timesteps=steps)


def test_shifted_persistence_prior_sources_fit_gate_and_round_trip(base_model, tmp_path):
    """persistence_shifts / persistence_gate: cell (r, c) copies the current codes of (r - s, c); beta_s starts
    from each shift's rate; the gate makes the bias depend on the state; shifts (0,) is the same-cell prior;
    L_world trains beta and the gate; save / load keeps both."""
    from tpsdrive.vlm.persistence_prior import PersistencePrior, ShiftedPersistencePrior, current_codes

    prior = ShiftedPersistencePrior((4, 4), (0, 1))
    cur = torch.arange(16)[None]  # (1, 16)
    src, ok = prior.sources(cur)
    assert torch.equal(src[0, :, 0], cur[0]) and bool(ok[0, :, 0].all())
    assert torch.equal(src[0, 4:, 1], cur[0, :12]) and not bool(ok[0, :4, 1].any()) and bool(ok[0, 4:, 1].all())
    future = torch.cat([torch.full((1, 4), 99), cur[:, :12]], 1).repeat(5, 1)  # the map moved one row down
    beta = prior.fit(cur.repeat(5, 1), future, K)
    assert float(beta[1]) == pytest.approx(math.log(0.999 / 0.001) + math.log(K - 1), rel=1e-6)  # p_1 = 1 (clamped)
    assert float(beta[0]) == pytest.approx(math.log(0.001 / 0.999) + math.log(K - 1), rel=1e-6)  # p_0 = 0
    same = ShiftedPersistencePrior((4, 4), (0,))
    logits = torch.randn(2, 16, K, generator=torch.Generator().manual_seed(1))
    codes = torch.randint(0, K, (2, 16), generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        same.beta.fill_(2.0)
    base = PersistencePrior(2.0)
    torch.testing.assert_close(same.add(logits, *same.sources(codes)), base.add(logits, *base.sources(codes)))
    with pytest.raises(ValueError, match="distinct rows"):
        ShiftedPersistencePrior((4, 4), (0, 4))

    plain = fit(fresh(base_model))
    cfg = dataclasses.replace(plain.config, persistence_prior=True, persistence_shifts=(0, 1), persistence_gate=True)
    model = TPSDriveModel(cfg, backbone=plain.backbone, planner=plain.planner)
    assert isinstance(model.persistence, ShiftedPersistencePrior) and model.persistence.gate is not None
    model.residual_heads.load_state_dict(plain.residual_heads.state_dict())
    batch, _ = make_batch(model, seed=8)
    h = torch.randn(4, N, SMALL.hidden_size, generator=torch.Generator().manual_seed(0))
    vocab = model.backbone.vocab
    cur = current_codes(batch[INPUT_IDS], vocab, N)
    with torch.no_grad():
        model.persistence.beta.copy_(torch.tensor([1.0, 2.0]))
        bias = model.world_code_logits(h, batch[INPUT_IDS]) - plain.world_code_logits(h, batch[INPUT_IDS])
    want = 1.0 * F.one_hot(cur, K).float()
    want[:, 4:] = torch.maximum(want[:, 4:], 2.0 * F.one_hot(cur[:, :12], K).float())  # agreeing sources: the max
    torch.testing.assert_close(bias, want)  # the zero-initialised gate adds nothing yet
    pair = ShiftedPersistencePrior((2, 1), (0, 1))
    with torch.no_grad():
        pair.beta.copy_(torch.tensor([1.0, 3.0]))
    agree = pair.add(torch.zeros(1, 2, 4), *pair.sources(torch.tensor([[2, 2]])))  # cell 1: both sources hold 2
    assert agree[0, 1].tolist() == [0.0, 0.0, 3.0, 0.0] and agree[0, 0].tolist() == [0.0, 0.0, 1.0, 0.0]
    with torch.no_grad():
        model.persistence.gate.weight.normal_(0, 0.1, generator=torch.Generator().manual_seed(3))
        gated = model.world_code_logits(h, batch[INPUT_IDS]) - plain.world_code_logits(h, batch[INPUT_IDS])
    assert not torch.allclose(gated, want)
    model.train()
    batch["current_residual_codes"] = torch.zeros(4, LEVELS, N, dtype=torch.long)
    model(batch, noise=torch.zeros(4, HORIZON, 4), timesteps=torch.full((4,), 3))[OUT_L_WORLD].backward()
    assert float(model.persistence.beta.grad.abs().min()) > 0 and float(model.persistence.gate.weight.grad.abs().max()) > 0
    model.save_pretrained(tmp_path / "m")
    again = TPSDriveModel.from_pretrained(tmp_path / "m")
    assert torch.equal(again.persistence.beta, model.persistence.beta.detach())
    assert torch.equal(again.persistence.gate.weight, model.persistence.gate.weight.detach())
    for bad, match in (({"persistence_shifts": (0, 1)}, "need persistence_prior"),
                       ({"persistence_prior": True, "persistence_shifts": (0, 0)}, "distinct rows")):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(plain.config, **bad)


@pytest.mark.parametrize("primary_logits", ["spatial", "full"])
def test_persistence_prior_adds_beta_at_the_current_codes_trains_and_round_trips(base_model, primary_logits, tmp_path):
    """persistence_prior: the world logits equal the plain model's plus beta at each cell's current code
    (the prompt's map), L_world's gradient reaches beta, beta starts from the persistence rate and is saved."""
    from tpsdrive.vlm.persistence_prior import current_codes

    plain = fit(fresh(base_model))
    cfg = dataclasses.replace(plain.config, persistence_prior=True, primary_logits=primary_logits)
    model = TPSDriveModel(cfg, backbone=plain.backbone, planner=plain.planner)
    current = torch.arange(8).repeat(10, 1)  # (10, 8): 3 of 4 cells unchanged
    future = torch.where(torch.arange(8) % 4 == 0, (current + 1) % K, current)
    model.fit_persistence_prior(current, future, torch.zeros(10, LEVELS, 8, dtype=torch.long),
                                torch.zeros(10, LEVELS, 8, dtype=torch.long))
    assert float(model.persistence.beta.detach()) == pytest.approx(math.log(0.75 / 0.25) + math.log(K - 1))
    with torch.no_grad():
        model.persistence.beta.fill_(3.0)
    model.residual_heads.load_state_dict(plain.residual_heads.state_dict())
    batch, futures = make_batch(model, seed=8)
    vocab = model.backbone.vocab
    h = torch.randn(4, N, SMALL.hidden_size, generator=torch.Generator().manual_seed(0))
    cur = current_codes(batch[INPUT_IDS], vocab, N)
    assert torch.equal(cur + vocab.bev_start, batch[INPUT_IDS].gather(1, batch[INPUT_IDS].eq(vocab.marker_id("<bev>"))
                                                                  .float().argmax(1, keepdim=True) + 1 + torch.arange(N)))
    with torch.no_grad():
        bias = model.world_code_logits(h, batch[INPUT_IDS]) - plain.world_code_logits(h, batch[INPUT_IDS])
    torch.testing.assert_close(bias, 3.0 * F.one_hot(cur, K).float())
    # the residual levels: one beta_l per level at each cell's current level-l code (batch CURRENT_RESIDUAL_CODES)
    cur_res = torch.randint(0, K_RES, (4, LEVELS, N), generator=torch.Generator().manual_seed(2))
    model.fit_persistence_prior(current, future, cur_res, torch.where(cur_res % 2 == 0, cur_res, (cur_res + 1) % K_RES))
    p_same = (cur_res % 2 == 0).double().mean(dim=(0, 2))
    torch.testing.assert_close(model.residual_persistence.beta.double(),
                               torch.log(p_same / (1 - p_same)) + math.log(K_RES - 1), atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        model.persistence.beta.fill_(3.0)
        model.residual_persistence.beta.copy_(torch.arange(1.0, LEVELS + 1))
        res_bias = model.residual_code_logits(h, cur_res) - plain.residual_code_logits(h)  # (4, N, L-1, K_res)
    torch.testing.assert_close(res_bias, F.one_hot(cur_res.transpose(1, 2), K_RES).float()
                               * torch.arange(1.0, LEVELS + 1)[:, None])
    with pytest.raises(KeyError, match="current_residual_codes"):
        model.residual_code_logits(h)
    model.train()
    batch["current_residual_codes"] = cur_res
    out = model(batch, noise=torch.zeros(4, HORIZON, 4), timesteps=torch.full((4,), 3))
    with torch.no_grad():
        ref = plain(batch, noise=torch.zeros(4, HORIZON, 4), timesteps=torch.full((4,), 3))
    assert not torch.allclose(out[OUT_L_WORLD_PRIMARY], ref[OUT_L_WORLD_PRIMARY])
    assert not torch.allclose(out[OUT_L_WORLD_RESIDUAL], ref[OUT_L_WORLD_RESIDUAL])
    out[OUT_L_WORLD].backward()
    assert model.persistence.beta.grad is not None and float(model.persistence.beta.grad.abs()) > 0
    assert bool((model.residual_persistence.beta.grad.abs() > 0).all())
    with torch.no_grad():
        model.persistence.beta.fill_(4.5)
    model.save_pretrained(tmp_path / "m")
    again = TPSDriveModel.from_pretrained(tmp_path / "m")
    assert float(again.persistence.beta) == 4.5 and not again.persistence.beta.requires_grad
    assert torch.equal(again.residual_persistence.beta, torch.arange(1.0, LEVELS + 1))
    (tmp_path / "m" / "persistence_prior.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="persistence_prior=True but no persistence_prior.safetensors"):
        TPSDriveModel.from_pretrained(tmp_path / "m")


# -- scheduled sampling -----------------------------------------------------------------------

def test_scheduled_sampling_feeds_the_teacher_forced_argmax_at_world_inputs_only(base_model):
    model = fit(fresh(base_model))
    batch, futures = make_batch(model, seed=31, batch_size=3)
    vocab = model.backbone.vocab
    world = batch["world_positions"]
    ids, fed = model.eval().feed_own_predictions(batch, 0.5, generator=torch.Generator().manual_seed(0))
    # Only world inputs change, only to <bev_*> ids, and a fed cell holds the argmax given the TRUE prefix.
    outside = torch.ones_like(ids, dtype=torch.bool).scatter_(1, world, False)
    assert torch.equal(ids[outside], batch["input_ids"][outside])
    assert bool(vocab.is_bev(ids.gather(1, world)).all())
    with torch.no_grad():
        h = model.backbone(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                           compute_logits=False).hidden_states
    head = model.lm_head_weight()[vocab.bev_start:vocab.bev_end]
    argmax = (h.gather(1, (world - 1)[..., None].expand(-1, -1, h.shape[-1])) @ head.t()).argmax(-1)
    assert torch.equal(ids.gather(1, world)[fed], argmax[fed] + vocab.bev_start)
    assert torch.equal(ids.gather(1, world)[~fed], futures[~fed] + vocab.bev_start)
    assert 0.3 < fed.float().mean().item() < 0.7  # 48 cells at p = 0.5
    assert not torch.equal(argmax, futures)  # a random model's argmax is not the truth: the test sees a change


def test_scheduled_sampling_losses_are_the_losses_of_the_mixed_sequence(base_model):
    """Training mode with p > 0 == the p = 0 losses of the mixed input (primary), residual CE over unfed cells."""
    model = fit(fresh(base_model)).train()
    model.config = dataclasses.replace(model.config, scheduled_sampling=0.5)
    batch, _ = make_batch(model, seed=32, batch_size=2)
    torch.manual_seed(7)
    out = model(batch, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(7)
    ids, fed = model.feed_own_predictions(batch, 0.5)
    model.config = dataclasses.replace(model.config, scheduled_sampling=0.0)
    mixed = {**batch, "input_ids": ids}
    ref = model(mixed, generator=torch.Generator().manual_seed(1))
    for key in (OUT_L_WORLD_PRIMARY, OUT_L_SCENE, OUT_L_MARKERS, OUT_L_PLAN):
        assert torch.allclose(out[key], ref[key], atol=1e-6), key
    # Residual CE by hand over the cells whose input stayed the true code.
    with torch.no_grad():
        h = model.backbone(input_ids=ids, attention_mask=batch["attention_mask"], compute_logits=False).hidden_states
        logits = model.residual_logits(h, batch["world_positions"])  # (B, N, L-1, K)
        ce = F.cross_entropy(logits.permute(0, 3, 2, 1), batch["residual_codes"], reduction="none")  # (B, L-1, N)
    keep = ~fed
    want = sum(ce[:, level][keep].mean() for level in range(LEVELS))
    assert 0 < keep.sum() < keep.numel()
    assert torch.allclose(out[OUT_L_WORLD_RESIDUAL], want, atol=1e-5)
    # Evaluation mode ignores it: the plain teacher-forced losses.
    model.config = dataclasses.replace(model.config, scheduled_sampling=0.5)
    model.eval()
    plain = model(batch, generator=torch.Generator().manual_seed(1))
    model.config = dataclasses.replace(model.config, scheduled_sampling=0.0)
    assert torch.allclose(plain[OUT_L_WORLD_PRIMARY], model(batch, generator=torch.Generator().manual_seed(1))[OUT_L_WORLD_PRIMARY])


def test_scheduled_sampling_probability_is_checked():
    with pytest.raises(ValueError, match="scheduled_sampling=1.0"):
        model_cfg(scheduled_sampling=1.0)


def test_residual_inputs_start_as_the_plain_model_train_reach_the_loss_and_round_trip(base_model, tmp_path):
    """residual_inputs: zero tables give the plain model's losses exactly; the tables get a gradient from the
    first step; once non-zero, B_t's residual codes change the losses (and scheduled sampling's argmax reads
    them too); saved and loaded; a batch without CURRENT_RESIDUAL_CODES is refused by name."""
    from tpsdrive.keys import ATTENTION_MASK, CURRENT_RESIDUAL_CODES

    plain = fit(fresh(base_model)).eval()
    cfg = dataclasses.replace(plain.config, residual_inputs=True)
    model = TPSDriveModel(cfg, backbone=plain.backbone, planner=plain.planner).eval()
    model.residual_heads.load_state_dict(plain.residual_heads.state_dict())
    batch, _ = make_batch(model, seed=11)
    cur = torch.randint(0, K_RES // 2, (4, LEVELS, N), generator=torch.Generator().manual_seed(1))  # half unused
    batch[CURRENT_RESIDUAL_CODES] = cur
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731 - the planner's noise, the same for every call
    want = plain(batch, generator=gen())
    got = model(batch, generator=gen())
    for k in (OUT_LOSS, OUT_L_SCENE, OUT_L_WORLD, OUT_L_PLAN):
        assert float(got[k].detach()) == float(want[k].detach()), k
    got[OUT_LOSS].backward()
    grad = model.residual_inputs.table.weight.grad  # ((L-1) * K_res, D)
    used = torch.zeros(LEVELS * K_RES, dtype=torch.bool)
    used[(cur + torch.arange(LEVELS)[None, :, None] * K_RES).flatten()] = True
    assert float(grad[used].abs().sum(-1).min()) > 0 and float(grad[~used].abs().max()) == 0
    model.zero_grad(set_to_none=True)
    with torch.no_grad():
        model.residual_inputs.table.weight.normal_(0, 1.0, generator=torch.Generator().manual_seed(2))
    moved = model(batch, generator=gen())
    other = model({**batch, CURRENT_RESIDUAL_CODES: (cur + 1) % K_RES}, generator=gen())
    assert float(moved[OUT_L_WORLD]) != float(other[OUT_L_WORLD])
    assert not torch.equal(model.world_argmax(batch), plain.world_argmax(batch))
    # only the current map's tokens move: the offsets are zero at every other position
    offsets = model.input_offsets(batch[INPUT_IDS], cur)
    assert int(offsets.abs().sum(-1).gt(0).sum(1).max()) == N
    assert batch[ATTENTION_MASK].shape == offsets.shape[:2]
    model.save_pretrained(tmp_path / "m")
    again = TPSDriveModel.from_pretrained(tmp_path / "m")
    assert torch.equal(again.residual_inputs.table.weight, model.residual_inputs.table.weight)
    assert float(again(batch, generator=gen())[OUT_L_WORLD]) == pytest.approx(float(moved[OUT_L_WORLD]), abs=1e-5)
    with pytest.raises(KeyError, match="current_residual_codes"):
        model({k: v for k, v in batch.items() if k != CURRENT_RESIDUAL_CODES}, generator=gen())
    with pytest.raises(ValueError, match="needs residual levels"):
        TPSDriveModel(dataclasses.replace(cfg, num_residual_levels=0), backbone=plain.backbone)
