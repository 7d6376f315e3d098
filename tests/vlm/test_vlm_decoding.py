"""Constrained decoding (tpsdrive.vlm.decoding): always parses, exactly N world tokens, cache == recompute, batching."""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np
import pytest
import torch
from PIL import Image

from tiny_tpsdrive import TINY_VLM
from tpsdrive.data.scene.template import SceneTemplate
from tpsdrive.vlm import (
    ACTION,
    IMAGE_PLACEHOLDER,
    SCENE_CLOSE,
    SCENE_OPEN,
    WORLD_CLOSE,
    WORLD_OPEN,
    LoRASettings,
    VLMConfig,
    build_backbone,
)
from tpsdrive.vlm.decoding import (
    ConstrainedDecoder,
    DecodingConfig,
    masked_logprobs,
    to_left_padding,
    token_texts,
)

FAMILIES = ("qwen3_5", "qwen3_vl")
TINY = dataclasses.replace(TINY_VLM, vision_depth=1)  # configs/tiny.yaml's backbone, one vision block
K, N = 16, 16
TEMPLATE = SceneTemplate()
TEXTS = ("Navigation command: turn left.", "You are the planner. Navigation command: go straight, the light is green.",
         "Ego status: speed 3.5 m/s")


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: tiny models, one intra-op thread


def backbone(family: str, seed: int = 0):
    bb = build_backbone(VLMConfig(family=family, tiny=TINY, seed=seed, lora=LoRASettings(r=4, alpha=8.0, dropout=0.0)),
                        num_codes=K)
    # move LoRA B and the new token rows off their initial values: the adapters take part in every forward
    with torch.no_grad():
        gen = torch.Generator().manual_seed(seed + 7)
        for name, p in bb.named_parameters():
            if p.requires_grad and ("lora_B" in name or "trainable_tokens_delta" in name):
                p.add_(torch.randn(p.shape, generator=gen) * 0.05)
    return bb


@pytest.fixture(scope="module", params=FAMILIES)
def bb(request):
    return backbone(request.param)


def image(seed: int) -> Image.Image:
    return Image.fromarray((np.random.default_rng(seed).random((32, 48, 3)) * 255).astype(np.uint8))


def prompts(bb, texts=TEXTS, images: bool = True):
    """Processor batch (right-padded), one image per prompt, each ending with <scene>."""
    strings = [(IMAGE_PLACEHOLDER if images else "") + t + SCENE_OPEN for t in texts]
    return bb.processor(strings, images=[image(i) for i in range(len(texts))] if images else None)


def one(batch, i: int, bb):
    """Row i of a processor batch on its own (its image's patches only, no padding)."""
    keep = batch["attention_mask"][i].bool()
    out = {"input_ids": batch["input_ids"][i:i + 1, keep], "attention_mask": batch["attention_mask"][i:i + 1, keep]}
    if "pixel_values" in batch:
        thw = batch["image_grid_thw"]
        sizes = thw.prod(-1).tolist()
        start = sum(sizes[:i])
        out["pixel_values"] = batch["pixel_values"][start:start + sizes[i]]
        out["image_grid_thw"] = thw[i:i + 1]
    return out


def generate(dec, batch, **cfg):
    gen = cfg.pop("generator", None)
    keys = ("input_ids", "attention_mask", "pixel_values", "image_grid_thw")
    return dec.generate(**{k: batch[k] for k in keys if k in batch}, config=DecodingConfig(**cfg), generator=gen)


def check_structure(dec, out, n: int):
    """Every row: a parsable scene span, `</scene>`, `<world>`, exactly n codes, `</world>`, the action prompt."""
    v = dec.vocab
    b = out.generated.shape[0]
    assert out.world_codes.shape == (b, n) and out.world_hidden.shape[:2] == (b, n)
    assert int(out.world_codes.min()) >= 0 and int(out.world_codes.max()) < K
    for i in range(b):
        TEMPLATE.parse(out.scene_texts[i])
        assert TEMPLATE.is_complete(out.scene_texts[i])  # the canonical form, not only a lenient parse
        s = int(out.scene_lengths[i])
        g = out.generated[i, : int(out.gen_lengths[i])].tolist()
        assert dec.bb.tokenizer.decode(g[:s]) == out.scene_texts[i]
        assert g[s] == v.marker_id(SCENE_CLOSE) and g[s + 1] == v.marker_id(WORLD_OPEN)
        assert all(v.bev_start <= t < v.bev_end for t in g[s + 2: s + 2 + n])
        assert g[s + 2 + n:] == [v.marker_id(WORLD_CLOSE), v.marker_id(ACTION)]
        assert v.marker_id(SCENE_CLOSE) not in g[:s] and not any(v.bev_start <= t < v.bev_end for t in g[:s])
        free = out.free_mask[i, : len(g)].tolist()
        assert free == [True] * (s + 1) + [False] + [True] * n + [False, False]
        assert not out.generated_mask[i, len(g):].any() and out.generated_mask[i, : len(g)].all()
        assert (out.logprobs[i, : len(g)] <= 1e-6).all() and (out.logprobs[i, ~out.free_mask[i]] == 0).all()
    assert out.scene_hidden.shape[:2] == out.scene_mask.shape == (b, int(out.scene_lengths.max()))
    assert out.action_hidden.shape[:2] == (b, 1)


# -- configuration and helpers ----------------------------------------------------------------

@pytest.mark.parametrize("kwargs, needle", [
    ({"temperature": 0.0}, "temperature=0.0"), ({"temperature": float("inf")}, "temperature=inf"),
    ({"top_p": 0.0}, "top_p=0.0"), ({"top_p": 1.5}, "top_p=1.5"), ({"max_scene_tokens": 0}, "max_scene_tokens=0"),
    ({"greedy": 1}, "greedy=1"),
])
def test_config_errors_name_the_bad_value(kwargs, needle):
    with pytest.raises(ValueError, match="DecodingConfig") as e:
        DecodingConfig(**kwargs)
    assert needle in str(e.value)


def test_masked_logprobs_is_the_renormalised_constrained_softmax():
    logits = torch.randn(2, 3, 7, requires_grad=True)
    masks = torch.rand(2, 3, 7) < 0.5
    masks[..., 0] = True
    lp = masked_logprobs(logits, masks, temperature=0.5)
    assert torch.isinf(lp[~masks]).all()
    torch.testing.assert_close(lp.exp().sum(-1), torch.ones(2, 3))
    ref = torch.log_softmax((logits / 0.5).masked_fill(~masks, -1e9), -1)
    torch.testing.assert_close(lp[masks], ref[masks])
    lp[masks].sum().backward()  # differentiable: Stage 3 ratios
    assert logits.grad is not None and (logits.grad[~masks] == 0).all()


def test_token_texts_carry_the_spaces_of_byte_level_tokens(bb):
    texts = token_texts(bb.tokenizer)
    tok = bb.tokenizer
    for tid in tok.encode(" Navigation command: turn left", add_special_tokens=False):
        assert texts[tid] == tok.decode([tok.encode("a", add_special_tokens=False)[0], tid])[1:]
    assert any(t.startswith(" ") for t in texts)  # 'Ġ' tokens are spaces, not dropped
    assert texts[bb.vocab.marker_id(SCENE_CLOSE)] == "" and texts[bb.vocab.bev_start] == ""
    assert texts[tok.pad_token_id] == ""


def test_left_padding_conversion():
    ids = torch.tensor([[5, 6, 7, 0, 0], [1, 2, 3, 4, 5], [0, 0, 8, 9, 0]])
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [0, 0, 1, 1, 0]])
    out_ids, out_mask = to_left_padding(ids, mask)
    assert out_ids.tolist() == [[0, 0, 5, 6, 7], [1, 2, 3, 4, 5], [0, 0, 0, 8, 9]]
    assert out_mask.tolist() == [[0, 0, 1, 1, 1], [1, 1, 1, 1, 1], [0, 0, 0, 1, 1]]
    with pytest.raises(ValueError, match="contiguous"):
        to_left_padding(ids, torch.tensor([[1, 0, 1, 0, 0], [1] * 5, [1] * 5]))


def test_prompt_must_end_with_the_scene_marker(bb):
    dec = ConstrainedDecoder(bb, N)
    batch = bb.processor(["no marker here"])
    with pytest.raises(ValueError, match="must end with the <scene> marker"):
        dec.generate(batch["input_ids"], batch["attention_mask"])
    with pytest.raises(ValueError, match="max_scene_tokens=5 is below the shortest scene text"):
        generate(dec, prompts(bb, images=False), max_scene_tokens=5)


# -- the guarantees -------------------------------------------------------------------------

@pytest.mark.parametrize("family", FAMILIES)
def test_random_models_always_parse_with_exactly_n_world_tokens(family):
    """20 seeds: 2 random models x 10 sampling seeds (budget-forced and natural scene ends), 3 prompts each."""
    lengths = set()
    for model_seed in range(2):
        bb = backbone(family, seed=model_seed)
        dec = ConstrainedDecoder(bb, N)
        batch = prompts(bb, images=model_seed == 0)
        for seed in range(10):
            budget = 90 if seed % 2 else 200  # 90 forces the completion fallback (the shortest text takes ~80)
            out = generate(dec, batch, greedy=False, temperature=1.0 + 0.1 * seed, top_p=1.0 if seed % 3 else 0.9,
                           max_scene_tokens=budget, generator=torch.Generator().manual_seed(seed))
            check_structure(dec, out, N)
            assert (out.scene_lengths <= budget).all()
            lengths.update(out.scene_lengths.tolist())
    assert len(lengths) > 3  # the rows close at different steps: the batch runs in different phases


def test_n64_world_tokens(bb):
    dec = ConstrainedDecoder(bb, 64)
    out = generate(dec, prompts(bb, TEXTS[:2]), max_scene_tokens=90)
    check_structure(dec, out, 64)


def test_greedy_is_deterministic_and_batched_equals_one_by_one(bb):
    dec = ConstrainedDecoder(bb, N)
    batch = prompts(bb)  # right-padded, rows of different lengths, one image each
    assert len(set(batch["attention_mask"].sum(1).tolist())) == len(TEXTS)
    out = generate(dec, batch, max_scene_tokens=200)
    again = generate(dec, batch, max_scene_tokens=200)
    check_structure(dec, out, N)
    assert torch.equal(out.generated, again.generated) and torch.equal(out.world_hidden, again.world_hidden)
    for i in range(len(TEXTS)):
        single = generate(dec, one(batch, i, bb), max_scene_tokens=200)
        g = int(single.gen_lengths[0])
        assert int(out.gen_lengths[i]) == g
        assert torch.equal(single.generated[0, :g], out.generated[i, :g])
        assert single.scene_texts[0] == out.scene_texts[i]
        torch.testing.assert_close(single.world_hidden[0], out.world_hidden[i], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(single.action_hidden[0], out.action_hidden[i], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(single.logprobs[0, :g], out.logprobs[i, :g], atol=1e-4, rtol=1e-4)


def test_cached_decode_equals_recompute_without_cache(bb):
    dec = ConstrainedDecoder(bb, 4)
    batch = prompts(bb, TEXTS[:2])
    cached = generate(dec, batch, max_scene_tokens=90)
    plain = generate(dec, batch, max_scene_tokens=90, use_cache=False)
    assert torch.equal(cached.generated, plain.generated)
    for name in ("world_hidden", "scene_hidden", "action_hidden", "logprobs"):
        torch.testing.assert_close(getattr(cached, name), getattr(plain, name), atol=1e-4, rtol=1e-4, msg=name)


def test_sampled_logprobs_and_hidden_states_match_a_full_forward_pass(bb):
    dec = ConstrainedDecoder(bb, N)
    batch = prompts(bb)
    out = generate(dec, batch, greedy=False, temperature=0.7, top_p=0.95, max_scene_tokens=120,
                   generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        full = bb(input_ids=out.sequences, attention_mask=out.attention_mask, pixel_values=batch["pixel_values"],
                  image_grid_thw=batch["image_grid_thw"])
    t, g = out.prompt_length, out.generated.shape[1]
    logits = full.logits[:, t - 1: t - 1 + g]  # the position before each generated token predicts it
    lp = masked_logprobs(logits, dec.allowed_masks(out, full_vocab=True), temperature=0.7)
    lp = lp.gather(2, out.generated[..., None])[..., 0]
    m = out.generated_mask
    torch.testing.assert_close(lp[m], out.logprobs[m], atol=1e-4, rtol=1e-4)
    # the same on the column set U (what a Stage 3 loss would use)
    lp_u = masked_logprobs(logits[..., dec.columns], dec.allowed_masks(out), temperature=0.7)
    col = torch.searchsorted(dec.columns.sort().values, out.generated)  # ids -> sorted positions
    col = dec.columns.sort().indices[col.clamp(max=len(dec.columns) - 1)]
    torch.testing.assert_close(lp_u.gather(2, col[..., None])[..., 0][m], out.logprobs[m], atol=1e-4, rtol=1e-4)
    # hidden states sit at the INPUT positions of their tokens (world z_n, scene text, action)
    h = full.hidden_states
    for i in range(out.generated.shape[0]):
        s = int(out.scene_lengths[i])
        torch.testing.assert_close(out.world_hidden[i], h[i, t + s + 2: t + s + 2 + N], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out.scene_hidden[i, :s], h[i, t: t + s], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out.action_hidden[i], h[i, t + s + 3 + N: t + s + 4 + N], atol=1e-4, rtol=1e-4)
        assert not out.scene_mask[i, s:].any() and (out.scene_hidden[i, s:] == 0).all()
    cond, mask = out.condition()
    assert cond.shape[:2] == mask.shape == (out.generated.shape[0], N + out.scene_hidden.shape[1] + 1)


def test_sampling_with_a_fixed_generator_is_reproducible(bb):
    dec = ConstrainedDecoder(bb, N)
    batch = prompts(bb, TEXTS[:2], images=False)
    runs = [generate(dec, batch, greedy=False, temperature=1.3, max_scene_tokens=120,
                     generator=torch.Generator().manual_seed(seed)) for seed in (11, 11, 12)]
    assert torch.equal(runs[0].generated, runs[1].generated) and torch.equal(runs[0].logprobs, runs[1].logprobs)
    assert not torch.equal(runs[0].generated[:, :20], runs[2].generated[:, :20])


def test_modules_training_mode_and_weights_are_restored(bb):
    """Decoding patches forwards (merged LoRA, fused norms, the DeltaNet step) only for the call."""
    dec = ConstrainedDecoder(bb, 4)
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    bb.train()
    try:
        out = generate(dec, prompts(bb, TEXTS[:1], images=False), max_scene_tokens=90)
        assert bb.training and not out.world_hidden.requires_grad
    finally:
        bb.eval()
    assert not [n for n, m in bb.named_modules() if "forward" in m.__dict__]
    after = bb.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    live = generate(dec, prompts(bb, TEXTS[:1], images=False), max_scene_tokens=90, merge_lora=False)
    assert torch.equal(live.generated, out.generated)
    torch.testing.assert_close(live.world_hidden, out.world_hidden, atol=1e-4, rtol=1e-4)


def test_qwen2_5_vl_decodes_the_same_with_and_without_cache():
    bb = backbone("qwen2_5_vl")
    dec = ConstrainedDecoder(bb, 4)
    batch = prompts(bb, TEXTS[:2])
    cached = generate(dec, batch, max_scene_tokens=90)
    check_structure(dec, cached, 4)
    plain = generate(dec, batch, max_scene_tokens=90, use_cache=False)
    assert torch.equal(cached.generated, plain.generated)
    torch.testing.assert_close(cached.world_hidden, plain.world_hidden, atol=1e-4, rtol=1e-4)


# -- the M-RoPE grid layout of the two maps (positions.py) -----------------------------------------
GRID = (4, 4)  # N = 16 cells


def map_prompts(bb, texts=TEXTS[:2], images: bool = True):
    """Prompts that hold a current map `<bev>` z_1..z_N `</bev>` (different codes per row) before <scene>."""
    rng = np.random.default_rng(5)
    maps = ["<bev>" + "".join(f"<bev_{int(c)}>" for c in rng.integers(0, K, N)) + "</bev>" for _ in texts]
    strings = [(IMAGE_PLACEHOLDER if images else "") + m + t + SCENE_OPEN for m, t in zip(maps, texts)]
    return bb.processor(strings, images=[image(i) for i in range(len(texts))] if images else None)


@pytest.fixture()
def grid_bb(bb):
    bb.spatial_grid = GRID
    yield bb
    bb.spatial_grid = None


def test_grid_positions_put_both_maps_on_one_frame_grid(grid_bb):
    """Cell (r, c) of the forecast sits at (P + 1, P + r, P + c), of the present at (P, P + r, P + c)."""
    from tpsdrive.vlm.vocab import BEV_OPEN

    bb = grid_bb
    dec = ConstrainedDecoder(bb, N)
    out = generate(dec, map_prompts(bb, images=False), max_scene_tokens=90)
    pos, _ = bb.rope_index(out.sequences, None, out.attention_mask)
    bb.spatial_grid = None
    text, _ = bb.rope_index(out.sequences, None, out.attention_mask)
    bb.spatial_grid = GRID
    r, c = torch.arange(N) // GRID[1], torch.arange(N) % GRID[1]
    t = out.prompt_length
    for i in range(out.sequences.shape[0]):
        cur = int((out.sequences[i] == bb.vocab.marker_id(BEV_OPEN)).nonzero()[0]) + 1
        p = int(text[0, i, cur])
        assert torch.equal(pos[:, i, cur:cur + N], torch.stack([torch.full((N,), p), p + r, p + c]))
        w = t + int(out.scene_lengths[i]) + 2
        assert torch.equal(pos[:, i, w:w + N], torch.stack([torch.full((N,), p + 1), p + r, p + c]))
        others = torch.ones(pos.shape[2], dtype=torch.bool)
        others[cur:cur + N] = others[w:w + N] = False
        assert torch.equal(pos[:, i, others], text[:, i, others])  # every other token keeps its text position


def test_grid_decoding_matches_a_full_forward_and_the_recompute_path(grid_bb):
    """Decoded log-probs and hidden states equal a teacher-forced pass of the sequences (same positions)."""
    bb = grid_bb
    dec = ConstrainedDecoder(bb, N)
    batch = map_prompts(bb, TEXTS[:2])
    for seed in range(20):  # a draw where the rows open <world> at different steps
        out = generate(dec, batch, greedy=False, temperature=0.8, max_scene_tokens=120,
                       generator=torch.Generator().manual_seed(seed))
        if out.scene_lengths[0] != out.scene_lengths[1]:
            break
    assert out.scene_lengths[0] != out.scene_lengths[1]
    check_structure(dec, out, N)
    with torch.no_grad():
        full = bb(input_ids=out.sequences, attention_mask=out.attention_mask, pixel_values=batch["pixel_values"],
                  image_grid_thw=batch["image_grid_thw"])
    t, g = out.prompt_length, out.generated.shape[1]
    lp = masked_logprobs(full.logits[:, t - 1: t - 1 + g], dec.allowed_masks(out, full_vocab=True), temperature=0.8)
    lp = lp.gather(2, out.generated[..., None])[..., 0]
    m = out.generated_mask
    torch.testing.assert_close(lp[m], out.logprobs[m], atol=1e-4, rtol=1e-4)
    for i in range(out.generated.shape[0]):
        s = int(out.scene_lengths[i])
        torch.testing.assert_close(out.world_hidden[i], full.hidden_states[i, t + s + 2: t + s + 2 + N],
                                   atol=1e-4, rtol=1e-4)
    plain = generate(dec, batch, greedy=False, temperature=0.8, max_scene_tokens=120, use_cache=False,
                     generator=torch.Generator().manual_seed(seed))
    assert torch.equal(plain.generated, out.generated)
    torch.testing.assert_close(plain.world_hidden, out.world_hidden, atol=1e-4, rtol=1e-4)
    # and the grid changes the model's states: text positions give other hidden states
    bb.spatial_grid = None
    with torch.no_grad():
        other = bb(input_ids=out.sequences, attention_mask=out.attention_mask, pixel_values=batch["pixel_values"],
                   image_grid_thw=batch["image_grid_thw"])
    bb.spatial_grid = GRID
    assert not torch.allclose(other.hidden_states[0, t:], full.hidden_states[0, t:], atol=1e-3)


# -- the persistence prior ----------------------------------------------------------------------

def test_persistence_prior_biases_the_world_steps_only_and_matches_a_full_forward(bb):
    """beta at each cell's current code (read from the prompt's map): a huge beta copies the map, the scene
    decode is untouched, and sampled log-probs equal a full forward's constrained softmax with beta added."""
    from tpsdrive.vlm.persistence_prior import PersistencePrior, current_codes

    batch = map_prompts(bb, texts=TEXTS)
    cur = current_codes(batch["input_ids"], bb.vocab, N)  # (B, N)
    copied = generate(ConstrainedDecoder(bb, N, persistence=PersistencePrior(1e4)), batch, greedy=True,
                      max_scene_tokens=120)
    plain = generate(ConstrainedDecoder(bb, N), batch, greedy=True, max_scene_tokens=120)
    assert torch.equal(copied.world_codes, cur) and not torch.equal(plain.world_codes, cur)
    assert copied.scene_texts == plain.scene_texts
    beta, temp = 2.0, 0.7
    dec = ConstrainedDecoder(bb, N, persistence=PersistencePrior(beta))
    out = generate(dec, batch, greedy=False, temperature=temp, top_p=0.95, max_scene_tokens=200,
                   generator=torch.Generator().manual_seed(3))
    check_structure(dec, out, N)
    assert len(set(out.scene_lengths.tolist())) > 1  # rows enter <world> at different steps: both decode paths
    with torch.no_grad():
        full = bb(input_ids=out.sequences, attention_mask=out.attention_mask, pixel_values=batch["pixel_values"],
                  image_grid_thw=batch["image_grid_thw"])
    t, g = out.prompt_length, out.generated.shape[1]
    logits = full.logits[:, t - 1: t - 1 + g].clone()  # (B, g, V)
    for i in range(logits.shape[0]):
        s = int(out.scene_lengths[i])
        logits[i, torch.arange(s + 2, s + 2 + N), bb.vocab.bev_start + cur[i]] += beta
    lp = masked_logprobs(logits, dec.allowed_masks(out, full_vocab=True), temperature=temp)
    lp = lp.gather(2, out.generated[..., None])[..., 0]
    m = out.generated_mask
    torch.testing.assert_close(lp[m], out.logprobs[m], atol=1e-4, rtol=1e-4)


def test_shifted_persistence_prior_copies_the_row_ahead_and_matches_a_full_forward(bb):
    """ShiftedPersistencePrior in the decoder: a huge beta on shift 1 copies the map one row down (row 0, whose
    source is off the map, gets no bias), and the gated prior's log-probs equal a full forward's."""
    from tpsdrive.vlm.persistence_prior import ShiftedPersistencePrior, current_codes

    batch = map_prompts(bb, texts=TEXTS)
    cur = current_codes(batch["input_ids"], bb.vocab, N)  # (B, 16), a 4 x 4 map
    prior = ShiftedPersistencePrior((4, 4), (1,))
    with torch.no_grad():
        prior.beta.fill_(1e4)
    out = generate(ConstrainedDecoder(bb, N, persistence=prior), batch, greedy=True, max_scene_tokens=120)
    assert torch.equal(out.world_codes[:, 4:], cur[:, :12])  # cell (r, c) <- (r - 1, c)
    plain = generate(ConstrainedDecoder(bb, N), batch, greedy=True, max_scene_tokens=120)
    assert torch.equal(out.world_codes[:, :4], plain.world_codes[:, :4])  # no source: the plain decode's codes
    gated = ShiftedPersistencePrior((4, 4), (0, 2), hidden_size=bb.hidden_size)
    with torch.no_grad():
        gated.beta.copy_(torch.tensor([1.5, 2.5]))
        gated.gate.weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(0))
    dec = ConstrainedDecoder(bb, N, persistence=gated)
    out = generate(dec, batch, greedy=False, temperature=0.7, top_p=0.95, max_scene_tokens=200,
                   generator=torch.Generator().manual_seed(3))
    assert len(set(out.scene_lengths.tolist())) > 1  # both decode paths
    with torch.no_grad():
        full = bb(input_ids=out.sequences, attention_mask=out.attention_mask, pixel_values=batch["pixel_values"],
                  image_grid_thw=batch["image_grid_thw"])
        t, g = out.prompt_length, out.generated.shape[1]
        logits = full.logits[:, t - 1: t - 1 + g].clone()  # (B, g, V)
        states = full.hidden_states[:, t - 1: t - 1 + g]
        src, ok = gated.sources(cur)
        for i in range(logits.shape[0]):
            w = torch.arange(int(out.scene_lengths[i]) + 2, int(out.scene_lengths[i]) + 2 + N)
            logits[i, w] = gated.add(logits[i, w], bb.vocab.bev_start + src[i], ok[i], states[i, w].float())
    lp = masked_logprobs(logits, dec.allowed_masks(out, full_vocab=True), temperature=0.7)
    lp = lp.gather(2, out.generated[..., None])[..., 0]
    m = out.generated_mask
    torch.testing.assert_close(lp[m], out.logprobs[m], atol=1e-4, rtol=1e-4)


# -- B_t's residual codes in the input ----------------------------------------------------------

def test_residual_inputs_enter_the_prefill_of_both_steppers_and_match_a_full_forward(bb):
    """residual_inputs: the current map's cells get + sum_l E_l[z(l)_n]; the cached and the recompute decode
    agree, a teacher-forced pass with the same offsets reproduces the decode's states and log-probs (images in
    the prompt, so the image placeholders must survive the offsets), zero tables decode as the plain model."""
    from tpsdrive.vlm.residual_inputs import ResidualInputEmbedding

    levels, k_res = 2, 8
    batch = map_prompts(bb, texts=TEXTS[:2])
    b = batch["input_ids"].shape[0]
    cur_res = torch.randint(0, k_res, (b, levels, N), generator=torch.Generator().manual_seed(4))
    zero = ResidualInputEmbedding(levels, k_res, bb.hidden_size)
    plain = generate(ConstrainedDecoder(bb, N), batch, greedy=True, max_scene_tokens=120)
    same = ConstrainedDecoder(bb, N, residual_inputs=zero).generate(
        batch["input_ids"], batch["attention_mask"], pixel_values=batch["pixel_values"],
        image_grid_thw=batch["image_grid_thw"], config=DecodingConfig(greedy=True, max_scene_tokens=120),
        current_residual=cur_res)
    assert torch.equal(same.generated, plain.generated)
    torch.testing.assert_close(same.world_hidden, plain.world_hidden, atol=1e-5, rtol=1e-5)

    emb = ResidualInputEmbedding(levels, k_res, bb.hidden_size)
    with torch.no_grad():
        emb.table.weight.normal_(0, 1.0, generator=torch.Generator().manual_seed(6))
    dec = ConstrainedDecoder(bb, N, residual_inputs=emb)
    with pytest.raises(ValueError, match="pass current_residual"):
        generate(dec, batch, greedy=True, max_scene_tokens=120)

    def run(**cfg):
        gen = cfg.pop("generator", None)
        return dec.generate(batch["input_ids"], batch["attention_mask"], pixel_values=batch["pixel_values"],
                            image_grid_thw=batch["image_grid_thw"], config=DecodingConfig(**cfg), generator=gen,
                            current_residual=cur_res)

    out = run(greedy=False, temperature=0.7, max_scene_tokens=200, generator=torch.Generator().manual_seed(3))
    again = run(greedy=False, temperature=0.7, max_scene_tokens=200, generator=torch.Generator().manual_seed(3),
                use_cache=False)
    check_structure(dec, out, N)
    assert torch.equal(out.generated, again.generated)
    torch.testing.assert_close(out.world_hidden, again.world_hidden, atol=1e-4, rtol=1e-4)
    greedy = run(greedy=True, max_scene_tokens=120)
    assert not torch.allclose(greedy.world_hidden, plain.world_hidden, atol=1e-3)  # the offsets reach the states
    with torch.no_grad():
        offsets = emb(out.sequences, cur_res, bb.vocab)  # (B, T', D): nonzero on the N map cells only
        full = bb(input_ids=out.sequences, attention_mask=out.attention_mask, pixel_values=batch["pixel_values"],
                  image_grid_thw=batch["image_grid_thw"], input_offsets=offsets)
    assert int(offsets.abs().sum(-1).gt(0).sum(1).min()) == int(offsets.abs().sum(-1).gt(0).sum(1).max()) == N
    t, g = out.prompt_length, out.generated.shape[1]
    lp = masked_logprobs(full.logits[:, t - 1: t - 1 + g], dec.allowed_masks(out, full_vocab=True), temperature=0.7)
    lp = lp.gather(2, out.generated[..., None])[..., 0]
    torch.testing.assert_close(lp[out.generated_mask], out.logprobs[out.generated_mask], atol=1e-4, rtol=1e-4)
    for i in range(b):
        s = int(out.scene_lengths[i])
        torch.testing.assert_close(out.world_hidden[i], full.hidden_states[i, t + s + 2: t + s + 2 + N],
                                   atol=1e-4, rtol=1e-4)


def test_residual_input_offsets_sit_on_the_map_cells_and_name_bad_codes(bb):
    from tpsdrive.vlm.residual_inputs import ResidualInputEmbedding

    batch = map_prompts(bb, texts=TEXTS[:2], images=False)
    ids = batch["input_ids"]
    emb = ResidualInputEmbedding(2, 8, bb.hidden_size)
    with torch.no_grad():
        emb.table.weight.copy_(torch.randn(16, bb.hidden_size, generator=torch.Generator().manual_seed(1)))
    res = torch.tensor([[[1] * N, [2] * N], [[3] * N, [7] * N]])  # (B=2, L-1=2, N)
    out = emb(ids, res, bb.vocab)
    start = ids.eq(bb.vocab.marker_id("<bev>")).float().argmax(1) + 1
    for i, (a, c) in enumerate(((1, 2), (3, 7))):
        want = emb.table.weight[a] + emb.table.weight[8 + c]  # level 2's codes index rows 8..15
        cells = torch.arange(int(start[i]), int(start[i]) + N)
        torch.testing.assert_close(out[i, cells], want.expand(N, -1))
        rest = torch.ones(ids.shape[1], dtype=torch.bool)
        rest[cells] = False
        assert (out[i, rest] == 0).all()
    with pytest.raises(ValueError, match=r"span \[1, 8\], outside \[0, 8\)"):
        emb(ids, res + (res == 7).long(), bb.vocab)
    with pytest.raises(ValueError, match=r"must be \(B, 2, N\)"):
        emb(ids, res[:, :1], bb.vocab)
    with pytest.raises(ValueError, match="input_offsets must be"):
        bb(input_ids=ids, attention_mask=batch["attention_mask"], input_offsets=out[:, :-1])


def test_current_codes_reads_the_prompt_map_and_names_what_is_missing(bb):
    from tpsdrive.vlm.persistence_prior import current_codes

    batch = map_prompts(bb, texts=TEXTS[:2], images=False)
    rng = np.random.default_rng(5)
    want = torch.from_numpy(np.stack([rng.integers(0, K, N) for _ in range(2)]))
    assert torch.equal(current_codes(batch["input_ids"], bb.vocab, N), want)
    with pytest.raises(ValueError, match=r"rows \[0, 1\] hold no current map"):
        current_codes(prompts(bb, TEXTS[:2], images=False)["input_ids"], bb.vocab, N)
