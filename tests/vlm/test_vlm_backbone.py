"""The VLM backbone (tpsdrive.vlm): tiny models of each family, processor, spatial vocabulary, LoRA, persistence."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing in here may download
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import dataclasses

import numpy as np
import pytest
import torch
from PIL import Image

from tiny_tpsdrive import TINY_VLM, fake_checkpoint
from tpsdrive.vlm import (
    IMAGE_PLACEHOLDER,
    QWEN_SPECIAL_TOKENS,
    SEGMENT_MARKERS,
    VLM_FAMILIES,
    Backbone,
    LoRASettings,
    TinyVLMConfig,
    VLMConfig,
    add_spatial_tokens,
    bev_token,
    build_backbone,
    build_tiny_tokenizer,
    load_base,
    trainable_parameter_budget,
)

# Smaller than the demo's tiny backbone: every build + forward here takes well under a second.
SMALL = TINY_VLM  # configs/tiny.yaml's backbone
K = 32  # spatial codes in these tests


def small_cfg(**kw) -> VLMConfig:
    tiny = kw.pop("tiny", SMALL)
    return VLMConfig(tiny=tiny, lora=LoRASettings(r=4, alpha=8.0, dropout=0.0), **kw)


def image(h: int, w: int, seed: int = 0) -> Image.Image:
    return Image.fromarray((np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8))


def prompt(vocab, n_images: int = 1) -> str:
    codes = "".join(bev_token(k) for k in (3, 10, K - 1))
    return (IMAGE_PLACEHOLDER * n_images + " Navigation command: turn left. <scene> clear day </scene>"
            f"<world>{codes}</world><action>")


# -- configuration ----------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, needle", [
    ({"family": "llava"}, "self.family='llava'"),
    ({"dtype": "int8"}, "self.dtype='int8'"),
    ({"language_model": "half"}, "self.language_model='half'"),
    ({"language_model": "full", "pretrained_path": "/models/q"}, "language_model='full' is for tiny"),
    ({"vision_encoder": "half"}, "self.vision_encoder='half'"),
    ({"pretrained_path": ""}, "self.pretrained_path=''"),
    ({"image_min_pixels": 0}, "image_min_pixels=0"),
    ({"language_model": "frozen", "vision_encoder": "frozen"}, "at least one of"),
])
def test_config_errors_name_the_bad_value(kwargs, needle):
    with pytest.raises(ValueError, match="VLMConfig") as e:
        VLMConfig(**kwargs)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_sub_config_errors():
    with pytest.raises(ValueError, match=r"self.r=0"):
        LoRASettings(r=0)
    with pytest.raises(ValueError, match=r"self.head_dim=12"):
        TinyVLMConfig(head_dim=12)
    with pytest.raises(ValueError, match=r"vision_window_size=20"):
        TinyVLMConfig(vision_window_size=20)
    # everything frozen (no peft at all) is a valid, if inert, configuration
    VLMConfig(language_model="frozen", vision_encoder="frozen", projector="frozen", train_new_token_rows=False)


# -- tokenizer and processor ------------------------------------------------------------------

def test_tiny_tokenizer_is_deterministic_lossless_and_has_qwen_special_tokens():
    a, b = build_tiny_tokenizer(), build_tiny_tokenizer()
    assert a.get_vocab() == b.get_vocab()
    ids = [a.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS]
    assert ids == list(range(ids[0], ids[0] + len(ids)))  # Qwen's order, after the learned vocabulary
    text = "<|im_start|>user\nTurn left at 3.5 m/s, Ünïcode ✓<|vision_start|><|image_pad|><|vision_end|><|im_end|>"
    enc = a(text, add_special_tokens=False)["input_ids"]
    assert a.decode(enc) == text
    assert enc.count(a.convert_tokens_to_ids("<|image_pad|>")) == 1
    assert a.image_token == "<|image_pad|>" and a.eos_token == "<|im_end|>"


@pytest.mark.parametrize("size", [(56, 56), (90, 160), (37, 123)])
def test_image_token_counts_match_the_image_grid(size):
    _, _, proc = load_base(small_cfg())
    h, w = size
    pix = proc.preprocess_images([image(h, w)])
    (t, gh, gw), = pix["image_grid_thw"].tolist()
    m = proc.merge_size
    assert pix["pixel_values"].shape == (t * gh * gw, 3 * 2 * proc.patch_size ** 2)
    n = t * gh * gw // m ** 2
    assert proc.num_image_tokens(pix["image_grid_thw"]) == [n]
    assert proc.tokens_for_size(h, w) == n
    # two images in the first text, one in the second: each placeholder expands to its own image's count
    imgs = [image(h, w, 1), image(2 * h, w, 2), image(h, 2 * w, 3)]
    batch = proc([IMAGE_PLACEHOLDER * 2 + " two", "one " + IMAGE_PLACEHOLDER], images=imgs)
    counts = proc.num_image_tokens(batch["image_grid_thw"])
    per_text = (batch["input_ids"] == proc.image_token_id).sum(1).tolist()
    assert per_text == [counts[0] + counts[1], counts[2]]
    assert torch.equal(batch["mm_token_type_ids"] == 1, batch["input_ids"] == proc.image_token_id)
    assert batch["attention_mask"].sum().item() == (batch["input_ids"] != proc.tokenizer.pad_token_id).sum().item()
    with pytest.raises(ValueError, match="2 <|image_pad|> placeholders in the text but 1 images"):
        proc([IMAGE_PLACEHOLDER * 2], images=imgs[:1])


# -- families -------------------------------------------------------------------------------

@pytest.mark.parametrize("family", VLM_FAMILIES)
def test_tiny_family_forward_with_an_image(family):
    bb = build_backbone(small_cfg(family=family), num_codes=K)
    batch = bb.processor([prompt(bb.vocab), "text only <action>"], images=[image(56, 56)])
    bb.eval()
    with torch.no_grad():
        out = bb(**batch)
    B, T = batch["input_ids"].shape
    assert out.hidden_states.shape == (B, T, bb.hidden_size)
    assert out.logits.shape == (B, T, bb.num_embeddings)
    assert torch.isfinite(out.logits).all()
    n_img = bb.processor.num_image_tokens(batch["image_grid_thw"])[0]
    assert (batch["input_ids"] == bb.processor.image_token_id).sum().item() == n_img
    # the image changes the text's hidden states (it reached the LM), and the pass is deterministic
    with torch.no_grad():
        other = bb(**{**batch, "pixel_values": batch["pixel_values"].flip(0)})
        again = bb(**batch)
    assert not torch.allclose(other.hidden_states[0, -1], out.hidden_states[0, -1])
    assert torch.equal(again.logits, out.logits)
    assert torch.equal(bb.embed(batch["input_ids"]), bb.get_input_embeddings()(batch["input_ids"]))
    with torch.no_grad():
        last = bb(**batch, logits_to_keep=1)
    torch.testing.assert_close(last.logits[:, 0], out.logits[:, -1])
    # incremental decoding with the cache (KV + linear-attention state) continues the M-RoPE positions
    ids, mask = batch["input_ids"][:1], batch["attention_mask"][:1]
    with torch.no_grad():
        ref = bb(input_ids=ids, attention_mask=mask, pixel_values=batch["pixel_values"],
                 image_grid_thw=batch["image_grid_thw"]).logits
        step = bb(input_ids=ids[:, :-2], attention_mask=mask[:, :-2], pixel_values=batch["pixel_values"],
                  image_grid_thw=batch["image_grid_thw"], use_cache=True)
        got = [step.logits[:, -1]]
        for i in (-2, -1):
            end = T + i + 1
            step = bb(input_ids=ids[:, end - 1:end], attention_mask=mask[:, :end], cache=step.cache, use_cache=True)
            got.append(step.logits[:, -1])
    torch.testing.assert_close(torch.stack(got, 1), ref[:, -3:], atol=1e-5, rtol=1e-4)


# -- spatial vocabulary -----------------------------------------------------------------------

def test_spatial_vocab_round_trip_and_init():
    model, tok, _ = load_base(small_cfg())
    n_base = len(tok)
    old_rows = model.get_input_embeddings().weight[:n_base].clone()
    vocab = add_spatial_tokens(tok, model, K)
    assert vocab.bev_end - vocab.bev_start == K and vocab.base_vocab_size == n_base
    assert [tok.convert_tokens_to_ids(bev_token(k)) for k in range(K)] == list(range(vocab.bev_start, vocab.bev_end))
    assert set(vocab.markers) == set(SEGMENT_MARKERS) and len(vocab.new_token_ids) == K + len(SEGMENT_MARKERS)
    assert model.get_input_embeddings().weight.shape[0] == len(tok) == n_base + K + len(SEGMENT_MARKERS)
    codes = np.random.default_rng(0).integers(0, K, size=(3, 5, 5))
    ids = vocab.codes_to_ids(codes)
    assert ids.shape == codes.shape and np.array_equal(vocab.ids_to_codes(ids), codes)
    t = torch.as_tensor(codes)
    assert torch.equal(vocab.ids_to_codes(vocab.codes_to_ids(t)), t)
    # the tokenizer maps the token strings to the same ids, and back
    text = "".join(bev_token(int(c)) for c in codes[0, 0])
    enc = tok(text, add_special_tokens=False)["input_ids"]
    assert enc == ids[0, 0].tolist() and tok.decode(enc) == text
    with pytest.raises(ValueError, match="outside"):
        vocab.codes_to_ids(np.array([K]))
    with pytest.raises(ValueError, match="not <bev_"):
        vocab.ids_to_codes(np.array([vocab.bev_start - 1]))
    # old rows untouched; new rows near the old mean, distinct, and rebuilt bit-identically
    w = model.get_input_embeddings().weight
    assert torch.equal(w[:n_base], old_rows)
    new = w[vocab.new_token_ids]
    assert (new - old_rows.mean(0)).abs().max() < 0.1 * old_rows.std()
    assert torch.unique(new, dim=0).shape[0] == new.shape[0]
    model2, tok2, _ = load_base(small_cfg())
    add_spatial_tokens(tok2, model2, K)
    assert torch.equal(model2.get_input_embeddings().weight, w)
    with pytest.raises(ValueError, match="already has"):
        add_spatial_tokens(tok, model, K)


# -- what trains ------------------------------------------------------------------------------

@pytest.mark.parametrize("tied", [True, False], ids=["tied", "untied"])
def test_only_the_new_token_rows_train(tied):
    cfg = small_cfg(tiny=dataclasses.replace(SMALL, tie_word_embeddings=tied))
    bb = build_backbone(cfg, num_codes=K)
    vocab, D = bb.vocab, bb.hidden_size
    new = torch.tensor(vocab.new_token_ids)
    old = torch.ones(bb.num_embeddings, dtype=torch.bool)
    old[new] = False
    emb0, head0 = (m.detach().clone() for m in bb.effective_token_matrices())
    counts = bb.trainable_parameter_counts()
    assert counts["token_rows"] == len(new) * D * (1 if tied else 2)
    assert counts["token_rows"] < 0.5 * counts["vocab_matrix"]
    matrices = [p for name, p in bb.named_parameters()
                if name.endswith(("embed_tokens.token_adapter.base_layer.weight", "lm_head.token_adapter.base_layer.weight"))]
    assert len(matrices) == (1 if tied else 2) and not any(p.requires_grad for p in matrices)  # the matrices stay frozen

    batch = bb.processor([prompt(vocab)], images=[image(56, 56)])
    bb.train()
    opt = torch.optim.AdamW([p for p in bb.parameters() if p.requires_grad], lr=1e-2)
    out = bb(**batch)
    # CE at the positions whose next token is a spatial token, over the new tokens' logits only
    ids = batch["input_ids"][0]
    pos = torch.nonzero(torch.isin(ids[1:], new)).squeeze(1)
    target = ids[1:][pos]
    logits = out.logits[0, pos][:, new]
    loss = torch.nn.functional.cross_entropy(logits, torch.searchsorted(new, target))
    loss.backward()
    opt.step()

    emb1, head1 = (m.detach() for m in bb.effective_token_matrices())
    assert torch.equal(emb1[old], emb0[old]) and torch.equal(head1[old], head0[old])  # bit-identical
    seen = torch.unique(ids[torch.isin(ids, new)])
    assert (emb1[seen] != emb0[seen]).any(1).all()  # every new token in the input moved
    assert (head1[new] != head0[new]).any(1).all()  # every new head row got a gradient through the softmax
    if tied:
        assert torch.equal(emb1, head1)


def test_lora_parts_follow_the_config():
    def lora_names(bb):
        return [n for n, p in bb.named_parameters() if "lora_" in n and p.requires_grad]

    bb = build_backbone(small_cfg(), num_codes=K)  # defaults: LM + vision LoRA, projector full
    names = lora_names(bb)
    assert any(".language_model.layers." in n for n in names)
    assert any(".visual.blocks." in n for n in names)
    assert not any(".visual.merger." in n for n in names)
    for n, p in bb.named_parameters():
        trainable_kind = "lora_" in n or "modules_to_save" in n or "trainable_tokens_delta" in n
        assert p.requires_grad == trainable_kind, n
    c = bb.trainable_parameter_counts()
    assert c["lora_lm"] > 0 and c["lora_vision"] > 0 and c["projector_full"] > 0 and c["other"] == 0
    # Qwen3.5's Gated DeltaNet projections get LoRA too
    assert any("linear_attn.in_proj_qkv.lora_A" in n for n in names)

    c = build_backbone(small_cfg(vision_encoder="frozen", projector="lora"), num_codes=K).trainable_parameter_counts()
    assert c["lora_vision"] == 0 and c["projector_full"] == 0 and c["lora_projector"] > 0
    c = build_backbone(small_cfg(vision_encoder="full", family="qwen3_vl"), num_codes=K).trainable_parameter_counts()
    assert c["vision_full"] > 0 and c["lora_vision"] == 0 and c["projector_full"] > 0
    frozen = build_backbone(small_cfg(language_model="frozen", vision_encoder="frozen", projector="frozen",
                                      train_new_token_rows=False), num_codes=K)
    assert not frozen.is_peft and frozen.trainable_parameter_counts()["total"] == 0


def test_builds_are_deterministic_and_checkpointing_changes_no_gradient():
    grads = []
    for gc in (False, True):
        bb = build_backbone(small_cfg(gradient_checkpointing=gc), num_codes=K)
        batch = bb.processor([prompt(bb.vocab)], images=[image(56, 56)])
        bb.train()
        bb(**batch).logits.logsumexp(-1).mean().backward()
        grads.append({n: p.grad for n, p in bb.named_parameters() if p.requires_grad})
    assert grads[0].keys() == grads[1].keys() and all(g is not None for g in grads[0].values())
    for n, g in grads[0].items():  # same seed: same weights and LoRA A; recomputation: same gradients
        torch.testing.assert_close(grads[1][n], g, atol=1e-6, rtol=1e-5, msg=n)


def test_save_load_round_trip_reproduces_logits(tmp_path):
    bb = build_backbone(small_cfg(), num_codes=K)
    batch = bb.processor([prompt(bb.vocab)], images=[image(56, 56)])
    bb.train()
    opt = torch.optim.AdamW([p for p in bb.parameters() if p.requires_grad], lr=1e-2)
    bb(**batch).logits.logsumexp(-1).mean().backward()  # any loss: moves LoRA B off zero, the rows, the projector
    opt.step()
    bb.eval()
    with torch.no_grad():
        ref = bb(**batch).logits
    bb.save_pretrained(tmp_path / "vlm")
    assert {p.name for p in (tmp_path / "vlm").iterdir()} == {"backbone.json", "processor", "adapter", "base"}
    re = Backbone.from_pretrained(tmp_path / "vlm")
    assert re.vocab == bb.vocab and re.tokenizer.get_vocab() == bb.tokenizer.get_vocab()
    with torch.no_grad():
        got = re(**re.processor([prompt(re.vocab)], images=[image(56, 56)])).logits
    assert torch.equal(got, ref)
    assert re.trainable_parameter_counts()["total"] == 0
    again = Backbone.from_pretrained(tmp_path / "vlm", trainable=True)
    assert again.trainable_parameter_counts()["total"] == bb.trainable_parameter_counts()["total"]


def test_local_checkpoint_directory_round_trip(tmp_path):
    ckpt, rows = fake_checkpoint(tmp_path / "ckpt")
    bb = build_backbone(small_cfg(pretrained_path=str(ckpt)), num_codes=K)
    assert bb.num_embeddings == rows  # the padded rows took the new tokens: no resize, no shrink
    assert bb.vocab.bev_end <= rows and bb.processor.tokens_for_size(56, 56) == 16
    batch = bb.processor([prompt(bb.vocab)], images=[image(56, 56)])
    bb.train()
    opt = torch.optim.AdamW([p for p in bb.parameters() if p.requires_grad], lr=1e-2)
    bb(**batch).logits.logsumexp(-1).mean().backward()
    opt.step()
    bb.eval()
    with torch.no_grad():
        ref = bb(**batch).logits
    bb.save_pretrained(tmp_path / "vlm")
    assert not (tmp_path / "vlm" / "base").exists()  # the checkpoint's weights are not copied
    re = Backbone.from_pretrained(tmp_path / "vlm")
    with torch.no_grad():
        assert torch.equal(re(**batch).logits, ref)
    with pytest.raises(ValueError, match="is a 'qwen3_5' model, but VLMConfig.family='qwen3_vl'"):
        build_backbone(small_cfg(pretrained_path=str(ckpt), family="qwen3_vl"))


def test_missing_checkpoint_is_a_one_line_error_naming_the_path(tmp_path):
    missing = str(tmp_path / "no" / "Qwen3.5-2B")
    with pytest.raises(FileNotFoundError) as e:
        build_backbone(VLMConfig(pretrained_path=missing))
    assert missing in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        build_backbone(VLMConfig(pretrained_path=str(tmp_path / "empty")))
    with pytest.raises(FileNotFoundError, match="not a saved Backbone"):
        Backbone.from_pretrained(tmp_path / "empty")


# Qwen3.5-2B's dimensions, from its public config.json (no weights involved).
QWEN3_5_2B_TEXT = {
    "vocab_size": 248320, "hidden_size": 2048, "intermediate_size": 6144, "num_hidden_layers": 24,
    "num_attention_heads": 8, "num_key_value_heads": 2, "head_dim": 256, "linear_num_key_heads": 16,
    "linear_num_value_heads": 16, "linear_key_head_dim": 128, "linear_value_head_dim": 128,
    "linear_conv_kernel_dim": 4, "full_attention_interval": 4, "tie_word_embeddings": True,
    "max_position_embeddings": 262144,
    "rope_parameters": {"rope_type": "default", "rope_theta": 1e7, "partial_rotary_factor": 0.25,
                        "mrope_section": [11, 11, 10], "mrope_interleaved": True},
}
QWEN3_5_2B_VISION = {
    "depth": 24, "hidden_size": 1024, "intermediate_size": 4096, "num_heads": 16, "patch_size": 16,
    "temporal_patch_size": 2, "spatial_merge_size": 2, "out_hidden_size": 2048, "num_position_embeddings": 2304,
}


def test_trainable_budget_of_the_real_2b_config():
    from transformers import Qwen3_5Config

    hf = Qwen3_5Config(text_config=QWEN3_5_2B_TEXT, vision_config=QWEN3_5_2B_VISION, tie_word_embeddings=True)
    n_new = 8192 + len(SEGMENT_MARKERS)  # the paper's K = 8,192 primary codes + markers
    b = trainable_parameter_budget(VLMConfig(pretrained_path="/models/Qwen3.5-2B"), hf, n_new)
    assert b["all"] == 2_213_241_664  # the checkpoint's 2.21 B parameters (without its MTP head)
    assert b["vocab_matrix"] == 248320 * 2048
    assert b["token_rows"] == n_new * 2048  # tied: one delta serves embedding and head
    assert b["total"] < 0.2 * b["vocab_matrix"] and b["total"] < 0.05 * b["all"]


def test_full_language_model_trains_the_tiny_decoder_layers_and_round_trips(tmp_path):
    """`language_model: full` (tiny only): decoder base weights train, the vocabulary keeps its old rows, save/load exact."""
    bb = build_backbone(small_cfg(language_model="full", vision_encoder="frozen", projector="frozen"), num_codes=K)
    counts = bb.trainable_parameter_counts()
    assert counts["lm_full"] > 5 * counts["lora_lm"] > 0 and counts["vision_full"] == counts["projector_full"] == 0
    named = dict(bb.named_parameters())
    layer = next(n for n in named if "layers.0." in n and n.endswith("mlp.down_proj.base_layer.weight"))
    embed = next(n for n in named if n.endswith("embed_tokens.token_adapter.base_layer.weight")
                 or n.endswith("embed_tokens.weight"))
    assert named[layer].requires_grad and not named[embed].requires_grad
    before = {n: p.detach().clone() for n, p in named.items()}
    batch = bb.processor([prompt(bb.vocab, n_images=0)])
    bb.train()
    opt = torch.optim.SGD([p for p in bb.parameters() if p.requires_grad], lr=1e-1)
    bb(**batch).logits.logsumexp(-1).mean().backward()
    opt.step()
    assert not torch.equal(named[layer], before[layer])  # a base weight of a decoder layer moved
    assert torch.equal(named[embed], before[embed])  # the old vocabulary rows did not
    bb.eval()
    with torch.no_grad():
        ref = bb(**batch).logits
    bb.save_pretrained(tmp_path / "vlm")
    re = Backbone.from_pretrained(tmp_path / "vlm")
    with torch.no_grad():
        assert torch.equal(re(**re.processor([prompt(re.vocab, n_images=0)])).logits, ref)
    assert re.trainable_parameter_counts()["total"] == 0
    again = Backbone.from_pretrained(tmp_path / "vlm", trainable=True)
    assert again.trainable_parameter_counts() == counts
