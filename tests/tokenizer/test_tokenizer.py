"""Agent-Centric Tokenizer (paper Sec. 3.2): code search, decode invariants, phases, checkpoints."""

from __future__ import annotations

import os

import pytest
import torch

from tpsdrive.keys import OUT_CODES, OUT_LOSS, OUT_RECONSTRUCTION
from tpsdrive.tokenizer import (
    AgentCentricTokenizer,
    ResidualQuantizer,
    TokenizerConfig,
    nearest_code,
    reconstruction_loss,
    split_error,
    squared_error_map,
)

C = 6


def tiny_config(**kw) -> TokenizerConfig:
    base = dict(in_channels=C, input_size=(32, 32), downsample=4, hidden_channels=16, latent_dim=16,
                num_levels=3, codebook_size=64, residual_codebook_size=64, kmeans_iters=3)
    base.update(kw)
    return TokenizerConfig(**base)


def bev_batch(n: int = 4, seed: int = 0) -> torch.Tensor:
    """(n, C, 32, 32): coarse 8 x 8 structure plus fine noise, so latent rows differ."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.nn.functional.interpolate(torch.randn(n, C, 8, 8, generator=g), size=(32, 32), mode="bilinear")
    return coarse + 0.1 * torch.randn(n, C, 32, 32, generator=g)


def initialised_model(**kw) -> AgentCentricTokenizer:
    """A tiny model whose every level has run its k-means init (one training forward per phase)."""
    torch.manual_seed(0)
    model = AgentCentricTokenizer(tiny_config(**kw))
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a few batches per phase also settle the BatchNorm running statistics
        for phase in ("primary", "residual"):
            model.set_phase(phase).train()
            for i in range(8):
                model(bev_batch(8, seed=100 + i), generator=gen)
    return model.set_phase("primary").eval()


def state_of(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_config_rejects_bad_values_and_names_them():
    with pytest.raises(ValueError, match="downsample=3"):
        tiny_config(downsample=3)
    with pytest.raises(ValueError, match="downsample=64"):
        tiny_config(downsample=64)
    with pytest.raises(ValueError, match="codebook_update='adam'"):
        tiny_config(codebook_update="adam")
    with pytest.raises(ValueError, match="init='zeros'"):
        tiny_config(init="zeros")
    assert TokenizerConfig().latent_size == (25, 25)
    assert TokenizerConfig().codebook_sizes == (8192,) * 4


def test_nearest_code_chunked_equals_unchunked():
    g = torch.Generator().manual_seed(0)
    x, cb = torch.randn(1000, 16, generator=g), torch.randn(300, 16, generator=g)
    assert torch.equal(nearest_code(x, cb, 0), nearest_code(x, cb, 97))


def test_encode_equals_brute_force_argmin_at_every_level():
    model = initialised_model()
    x = bev_batch(3, seed=5)
    codes = model.encode(x)  # (B, L, H', W')
    assert codes.shape == (3, 3, 8, 8) and codes.dtype == torch.long
    with torch.no_grad():
        r = model.embed(x).permute(0, 2, 3, 1).reshape(-1, 16)  # (N, D') level-1 input
    flat = codes.permute(0, 2, 3, 1).reshape(-1, 3)  # (N, L)
    for level, cb in enumerate(model.codebooks):
        cb = cb.detach()
        d = ((r[:, None, :] - cb[None, :, :]) ** 2).sum(-1)  # (N, K) brute force, Eq. 1
        chosen = d.gather(1, flat[:, level:level + 1]).squeeze(1)
        best, arg = d.min(1)
        assert torch.allclose(chosen, best, rtol=1e-5, atol=1e-6), f"level {level + 1}"
        top2 = d.topk(2, dim=1, largest=False).values  # (N, 2)
        scale = r.pow(2).sum(1) + top2[:, 0]  # magnitude of the fp32 distance terms
        clear = (top2[:, 1] - top2[:, 0]) > 1e-4 * scale  # rows without a numerical near-tie
        assert clear.float().mean() > 0.8
        assert torch.equal(flat[clear, level], arg[clear]), f"level {level + 1}"
        r = r - cb[flat[:, level]]  # what this level leaves for the next


def test_decode_of_encode_equals_decoding_summed_code_vectors():
    model = initialised_model()
    x = bev_batch(2, seed=6)
    codes = model.encode(x)
    with torch.no_grad():
        cbs = model.codebooks
        q = sum(cbs[l][codes[:, l]] for l in range(3))  # (B, H', W', D')
        expected = model.decoder(q.permute(0, 3, 1, 2))
        out = model(x, levels=3)
        assert torch.allclose(model.decode(codes), expected, atol=1e-6)
        assert torch.allclose(out[OUT_RECONSTRUCTION], expected, atol=1e-5)
        assert torch.equal(out[OUT_CODES], codes)
        # levels=1 uses the primary codebook only: residual codes do not matter
        only_primary = model.decoder(cbs[0][codes[:, 0]].permute(0, 3, 1, 2))
        scrambled = codes.clone()
        scrambled[:, 1:] = torch.randint(0, 64, scrambled[:, 1:].shape)
        assert torch.allclose(model.decode(codes, levels=1), only_primary, atol=1e-6)
        assert torch.equal(model.decode(scrambled, levels=1), model.decode(codes, levels=1))
        assert not torch.allclose(model.decode(codes, levels=1), model.decode(codes))


@pytest.mark.parametrize("update", ["ema", "grad"])
def test_losses_fall_on_a_fixed_batch(update):
    torch.manual_seed(0)
    model = AgentCentricTokenizer(tiny_config(codebook_update=update)).train()
    x, gen = bev_batch(4, seed=2), torch.Generator().manual_seed(0)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    losses = []
    for _ in range(40):
        out = model(x, generator=gen)
        opt.zero_grad()
        out[OUT_LOSS].backward()
        opt.step()
        losses.append(float(out[OUT_LOSS].detach()))
    assert all(map(lambda v: v == v, losses))
    assert losses[-1] < 0.7 * losses[0], losses[::10]


@pytest.mark.parametrize("update", ["ema", "grad"])
def test_residual_phase_freezes_encoder_primary_codebook_and_decoder(update):
    model = initialised_model(codebook_update=update).set_phase("residual").train()
    assert not model.encoder.training and not model.decoder.training  # BN stays in eval mode
    frozen = {"E": state_of(model.encoder), "D": state_of(model.decoder), "V1": state_of(model.quantizer.levels[0])}
    residual_before = [cb.embed.detach().clone() for cb in model.quantizer.levels[1:]]
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.1)  # all params: frozen ones get no grad
    gen = torch.Generator().manual_seed(0)
    for step in range(3):
        out = model(bev_batch(4, seed=10 + step), generator=gen)
        assert out[OUT_CODES].shape[1] == 3
        opt.zero_grad()
        if out[OUT_LOSS].requires_grad:  # "ema": V2.. learn by EMA, nothing has a gradient
            out[OUT_LOSS].backward()
        opt.step()
    for name, mod in (("E", model.encoder), ("D", model.decoder), ("V1", model.quantizer.levels[0])):
        after = mod.state_dict()
        assert all(torch.equal(v, after[k]) for k, v in frozen[name].items()), name
    for before, cb in zip(residual_before, model.quantizer.levels[1:]):
        assert not torch.equal(before, cb.embed.detach())


def test_primary_phase_uses_and_updates_level_one_only():
    model = initialised_model().train()
    residual_before = [state_of(cb) for cb in model.quantizer.levels[1:]]
    out = model(bev_batch(), generator=torch.Generator().manual_seed(0))
    assert out[OUT_CODES].shape[1] == 1
    for before, cb in zip(residual_before, model.quantizer.levels[1:]):
        assert all(torch.equal(v, cb.state_dict()[k]) for k, v in before.items())


def test_forward_returns_the_same_keys_in_every_phase_and_mode():
    model = initialised_model()
    keys = set(model.train()(bev_batch()).keys())
    assert set(model.eval()(bev_batch(), levels=2).keys()) == keys
    assert set(model.set_phase("residual").train()(bev_batch()).keys()) == keys


def test_save_pretrained_round_trip(tmp_path):
    model = initialised_model().set_phase("residual")
    model.save_pretrained(str(tmp_path))
    assert sorted(os.listdir(tmp_path)) == ["config.json", "model.safetensors"]  # no temp files left
    loaded = AgentCentricTokenizer.from_pretrained(str(tmp_path))
    assert loaded.config == model.config and loaded.phase == "residual"
    model.eval()
    x = bev_batch(2, seed=3)
    codes = model.encode(x)
    assert torch.equal(loaded.encode(x), codes)
    with torch.no_grad():
        assert torch.equal(loaded.decode(codes), model.decode(codes))
    for a, b in zip(loaded.quantizer.levels, model.quantizer.levels):
        assert torch.equal(a.cluster_size, b.cluster_size) and bool(a.initted)


@pytest.mark.parametrize("update", ["ema", "grad"])
def test_dead_code_restart_revives_unused_codes(update):
    cfg = tiny_config(codebook_update=update, dead_code_threshold=0.5, num_levels=1)
    q = ResidualQuantizer(cfg).train()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(512, 16, generator=g)
    q(x, generator=g)  # k-means init
    dead = torch.arange(10)
    with torch.no_grad():
        q.levels[0].embed[dead] = 1e3  # far from every row: never chosen
        q.levels[0].cluster_size[dead] = 0.0
    assert not torch.isin(q.eval().encode(x)[:, 0], dead).any()
    out = q.train()(x, generator=g)
    assert int(out.restarted[0]) >= 10
    emb = q.levels[0].embed.detach()
    assert emb[dead].abs().max() < x.abs().max() + 1e-6  # moved onto rows of the batch
    used = torch.isin(dead, q.eval().encode(x)[:, 0])
    assert used.sum() >= 8, used


def test_seeded_init_is_reproducible():
    def init_codebook(model_seed: int, gen_seed: int) -> torch.Tensor:
        torch.manual_seed(model_seed)
        model = AgentCentricTokenizer(tiny_config()).train()
        model(bev_batch(4, seed=1), generator=torch.Generator().manual_seed(gen_seed))
        return model.codebooks[0].detach().clone()

    a = init_codebook(0, 7)
    assert torch.equal(a, init_codebook(0, 7))
    assert not torch.equal(a, init_codebook(0, 8))


def test_reconstruction_losses_and_per_cell_split():
    g = torch.Generator().manual_seed(0)
    rec, tgt = torch.randn(2, C, 8, 8, generator=g), torch.randn(2, C, 8, 8, generator=g)
    err = squared_error_map(rec, tgt)
    assert err.shape == (2, 8, 8)
    assert torch.allclose(reconstruction_loss(rec, tgt), torch.nn.functional.mse_loss(rec, tgt))
    assert torch.allclose(reconstruction_loss(rec, tgt, torch.ones(2, 8, 8)), reconstruction_loss(rec, tgt))
    mask = torch.zeros(2, 8, 8, dtype=torch.bool)
    mask[:, :2] = True
    agent, background = split_error(err, mask)
    assert torch.allclose(agent, err[:, :2].mean()) and torch.allclose(background, err[:, 2:].mean())
    assert torch.allclose(reconstruction_loss(rec, tgt, mask.float()), agent)


def test_channel_weights_weight_each_channels_error_and_reach_the_models_loss():
    g = torch.Generator().manual_seed(0)
    rec, tgt = torch.randn(2, C, 8, 8, generator=g), torch.randn(2, C, 8, 8, generator=g)
    per_channel = (rec - tgt).pow(2).mean((0, 2, 3))  # (C,)
    w = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 11.0])  # channel 5 counts 11 times: (sum_0..4 + 11 c5) / 16
    assert torch.allclose(reconstruction_loss(rec, tgt, channel_weight=w), (per_channel[:5].sum() + 11 * per_channel[5]) / 16)
    assert torch.allclose(reconstruction_loss(rec, tgt, channel_weight=torch.full((C,), 3.0)), reconstruction_loss(rec, tgt))
    with pytest.raises(ValueError, match="channel_weight of shape"):
        reconstruction_loss(rec, tgt, channel_weight=torch.ones(C - 1))
    # the model's L_rec uses its config's weights: only channel 5 counts -> its error alone
    torch.manual_seed(0)
    only5 = AgentCentricTokenizer(tiny_config(channel_weights=(0, 0, 0, 0, 0, 1))).eval()
    torch.manual_seed(0)
    plain = AgentCentricTokenizer(tiny_config()).eval()
    bev = bev_batch(2)
    out5, out = only5(bev), plain(bev)
    assert torch.allclose(out5[OUT_RECONSTRUCTION], out[OUT_RECONSTRUCTION])  # same weights, same forward
    assert torch.allclose(out5["rec_loss"], (out5[OUT_RECONSTRUCTION][:, 5] - bev[:, 5]).pow(2).mean())
    assert "channel_weight" not in only5.state_dict()  # from the config, so older weights files still load
    for bad in ((1.0,) * (C - 1), (0.0,) * C, (1, 1, 1, 1, 1, -1)):
        with pytest.raises(ValueError, match="channel_weights"):
            tiny_config(channel_weights=bad)


def test_stage1_rec_channel_weights_resolve_by_channel_name_into_the_tokenizer():
    from tpsdrive.config import ConfigError, load_config

    cfg = load_config("configs/demo.yaml", ["stage1.rec_channel_weights={'hist*_ego': 20, 'lane': 2}"])
    names = cfg.bev.channel_names
    w = dict(zip(names, cfg.tokenizer.channel_weights))
    assert len(cfg.tokenizer.channel_weights) == len(names) == cfg.tokenizer.in_channels
    assert w["hist1_ego"] == w["hist2_ego"] == 20 and w["lane"] == 2
    assert {v for n, v in w.items() if n not in ("hist1_ego", "hist2_ego", "lane")} == {1.0}
    assert load_config("configs/demo.yaml", []).tokenizer.channel_weights == ()
    with pytest.raises(ConfigError, match="match none of the BEV channels"):
        load_config("configs/demo.yaml", ["stage1.rec_channel_weights={'hist9_*': 5}"])
    with pytest.raises(ConfigError, match="finite numbers >= 0"):
        load_config("configs/demo.yaml", ["stage1.rec_channel_weights={'lane': -1}"])
    focus = load_config("configs/demo.yaml", ["stage1.rec_cell_focus={'hist*_ego': 50}"])
    assert {n for n, v in zip(names, focus.tokenizer.cell_focus) if v} == {"hist1_ego", "hist2_ego"}
    assert set(focus.tokenizer.cell_focus) == {0.0, 50.0} and focus.tokenizer.channel_weights == ()


def test_cell_focus_weights_the_cells_a_channel_marks():
    torch.manual_seed(0)
    focus = AgentCentricTokenizer(tiny_config(cell_focus=(0, 0, 0, 0, 0, 9))).eval()
    bev = bev_batch(2)
    bev[:, 5] = 0.0
    bev[:, 5, 3:5, 7:9] = 1.0  # 4 marked cells per map
    out = focus(bev)
    err = (out[OUT_RECONSTRUCTION] - bev).pow(2).mean(1)  # (2, 32, 32)
    w = torch.ones_like(err)
    w[:, 3:5, 7:9] = 10.0  # 1 + 9
    assert torch.allclose(out["rec_loss"], (w * err).sum() / w.sum())
    assert not torch.allclose(out["rec_loss"], err.mean())
    with pytest.raises(ValueError, match="cell_focus"):
        tiny_config(cell_focus=(1.0,) * (C - 1))


def test_latent_rec_weight_adds_the_decoders_error_on_the_unquantized_latent_in_the_primary_phase():
    """loss(w) - loss(0) = w * L_rec(D(e), B) in the primary phase (same forward otherwise); the residual phase's
    loss is unchanged; and the term is what trains D on e: training with it lowers L_rec(D(e)) more."""
    from tpsdrive.tokenizer.losses import reconstruction_loss

    torch.manual_seed(0)
    base = AgentCentricTokenizer(tiny_config()).eval()
    torch.manual_seed(0)
    with_term = AgentCentricTokenizer(tiny_config(latent_rec_weight=2.0)).eval()
    bev = bev_batch(2)
    out0, out2 = base(bev), with_term(bev)
    extra = reconstruction_loss(base.decoder(base.embed(bev)), bev)
    torch.testing.assert_close(out2[OUT_LOSS] - out0[OUT_LOSS], 2.0 * extra)
    torch.testing.assert_close(out2[OUT_RECONSTRUCTION], out0[OUT_RECONSTRUCTION])
    base.set_phase("residual"), with_term.set_phase("residual")
    torch.testing.assert_close(with_term(bev)[OUT_LOSS], base(bev)[OUT_LOSS])
    with pytest.raises(ValueError, match="latent_rec_weight"):
        tiny_config(latent_rec_weight=-1.0)

    def latent_error_after_training(weight: float) -> float:
        torch.manual_seed(0)
        tok = AgentCentricTokenizer(tiny_config(latent_rec_weight=weight)).train()
        opt = torch.optim.Adam([p for p in tok.parameters() if p.requires_grad], lr=3e-3)
        gen = torch.Generator().manual_seed(0)
        for step in range(30):
            opt.zero_grad()
            tok(bev_batch(8, seed=step % 4), generator=gen)[OUT_LOSS].backward()
            opt.step()
        tok.eval()
        with torch.no_grad():
            x = bev_batch(8, seed=50)
            return float(reconstruction_loss(tok.decoder(tok.embed(x)), x))

    assert latent_error_after_training(1.0) < latent_error_after_training(0.0)
