"""Call-scoped fast forward paths of the cached decode (decoder.py, "Cache"): merged LoRA linears, fused
float32 RMSNorms, a single-token Gated-DeltaNet step. Each patches instance-level `forward`s for the
call's duration and restores them on exit; weights are never touched.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
import torch.nn.functional as F

def effective_rows(module: torch.nn.Module, ids: torch.Tensor) -> torch.Tensor:
    """Rows `ids` of an embedding / LM-head weight as the forward pass uses them (peft token deltas swapped in)."""
    adapter = getattr(module, "token_adapter", None)
    base = adapter.base_layer.weight if adapter is not None else module.weight
    ids = ids.to(base.device)
    rows = base.index_select(0, ids).clone()
    if adapter is None or getattr(adapter, "disable_adapters", False) or getattr(adapter, "merged", False):
        return rows
    for name in adapter.active_adapters:
        if name not in adapter.trainable_tokens_delta:
            continue
        token_idx = torch.as_tensor(adapter.token_indices[name], device=base.device)
        delta = adapter.trainable_tokens_delta[name]
        slot = torch.full((base.shape[0],), -1, dtype=torch.long, device=base.device)
        slot[token_idx] = torch.arange(token_idx.numel(), device=base.device)
        where = slot[ids]  # (|U|,) row of the delta, -1 = a frozen row
        hit = where >= 0
        rows[hit] = delta[where[hit]].to(rows)
    return rows


class _ForwardPatches:
    """A context that sets instance-level `forward` overrides on entry (subclasses: `patch`) and removes every
    one on exit, so the modules are exactly as before (their weights are never touched)."""

    def __init__(self, root: torch.nn.Module, enabled: bool = True) -> None:
        self.root, self.enabled = root, enabled
        self.patched: list[torch.nn.Module] = []

    def __enter__(self):
        if self.enabled:
            self.patch()
        return self

    def patch(self) -> None:
        raise NotImplementedError

    def __exit__(self, *exc) -> None:
        for m in self.patched:
            del m.forward
        self.patched.clear()


class MergedLoRA(_ForwardPatches):
    """Context: every vanilla peft LoRA linear under `root` forwards as F.linear(x, W + sum_a delta_a, b).

    The merged weights are computed on entry (one copy per adapted linear); on exit the
    instance-level `forward` overrides are removed, so the modules and their weights are
    exactly as before. Layers with adapters disabled / already merged / a LoRA variant
    (DoRA, ...) keep their own forward.
    """

    def patch(self) -> None:
        try:
            from peft.tuners.lora import LoraLayer
        except ImportError:  # pragma: no cover - peft is a dependency
            return
        for m in self.root.modules():
            if not isinstance(m, LoraLayer) or not isinstance(getattr(m, "base_layer", None), torch.nn.Linear):
                continue
            if m.disable_adapters or m.merged or any(a in m.lora_variant for a in m.active_adapters):
                continue
            active = [a for a in m.active_adapters if a in m.lora_A]
            base = m.base_layer
            w = base.weight
            if active:
                w = w + sum(m.get_delta_weight(a) for a in active).to(w.dtype)
            m.forward = functools.partial(F.linear, weight=w.detach(), bias=base.bias)
            self.patched.append(m)


# RMSNorm classes of the LM -> whether the scale is (1 + weight) (Qwen3.5) or weight (Qwen3-VL, Qwen2.5-VL)
RMS_NORMS = {"Qwen3_5RMSNorm": True, "Qwen3VLTextRMSNorm": False, "Qwen2RMSNorm": False}


class FusedNorms(_ForwardPatches):
    """Context: the LM's float32 RMSNorm modules forward as one `F.rms_norm` (scale precomputed) instead of 7 ops.

    Same math as the transformers classes in `RMS_NORMS` (float32 throughout); other dtypes and
    classes keep their own forward. Instance-level overrides, removed on exit.
    """

    def patch(self) -> None:
        for m in self.root.modules():
            offset = RMS_NORMS.get(type(m).__name__)
            w = getattr(m, "weight", None)
            eps = getattr(m, "variance_epsilon", getattr(m, "eps", None))
            if offset is None or w is None or eps is None or w.dtype != torch.float32 or w.ndim != 1:
                continue
            scale = (1.0 + w.detach()) if offset else w.detach()
            m.forward = functools.partial(F.rms_norm, normalized_shape=(w.shape[0],), weight=scale, eps=float(eps))
            self.patched.append(m)


def gated_deltanet_step(m: torch.nn.Module, cache, hidden_states: torch.Tensor, **kwargs) -> torch.Tensor:
    """One cached decode token through a Qwen3.5 Gated-DeltaNet layer `m`: (B, 1, D) -> (B, 1, D).

    The math of transformers' single-token path (causal_conv1d_update + the recurrent gated
    delta rule with q/k l2-norm), written as a handful of in-place tensor ops on the cache's
    conv state (B, C, k) and recurrent state (B, H_v, d_k, d_v).
    """
    b = hidden_states.shape[0]
    li = m.layer_idx
    conv = cache.get_conv_state(li)
    state = cache.get_recurrent_state(li)
    x = hidden_states[:, 0]
    qkv = m.in_proj_qkv(x)  # (B, C)
    z = m.in_proj_z(x)
    beta = m.in_proj_b(x).float().sigmoid()  # (B, H_v)
    g = -m.A_log.float().exp() * F.softplus(m.in_proj_a(x).float() + m.dt_bias)
    conv[..., :-1] = conv[..., 1:].clone()
    conv[..., -1] = qkv
    cache.increase_count(li, 0)
    y = (conv * m.conv1d.weight[:, 0]).sum(-1)
    if m.conv1d.bias is not None:
        y = y + m.conv1d.bias
    y = F.silu(y)
    q, k, v = torch.split(y, [m.key_dim, m.key_dim, m.value_dim], dim=-1)
    rep = m.num_v_heads // m.num_k_heads
    q = q.reshape(b, m.num_k_heads, m.head_k_dim).float()
    k = k.reshape(b, m.num_k_heads, m.head_k_dim).float()
    if rep > 1:
        q, k = q.repeat_interleave(rep, 1), k.repeat_interleave(rep, 1)
    q = q * torch.rsqrt((q * q).sum(-1, keepdim=True) + 1e-6) / (m.head_k_dim ** 0.5)
    k = k * torch.rsqrt((k * k).sum(-1, keepdim=True) + 1e-6)
    v = v.reshape(b, m.num_v_heads, m.head_v_dim).float()
    s32 = state if state.dtype == torch.float32 else state.float()
    s32.mul_(g.exp()[..., None, None])
    delta = (v - (s32 * k[..., None]).sum(-2)) * beta[..., None]  # (B, H_v, d_v)
    s32.add_(k[..., None] * delta[..., None, :])
    o = (s32 * q[..., None]).sum(-2)  # (B, H_v, d_v)
    if s32 is not state:
        state.copy_(s32)
    o = m.norm(o.reshape(-1, m.head_v_dim).to(x.dtype), z.reshape(-1, m.head_v_dim))
    return m.out_proj(o.reshape(b, 1, -1))


class FastLinearAttention:
    """Context: Qwen3.5 Gated-DeltaNet layers of `layers` take `gated_deltanet_step` for (B, 1) inputs with `cache`."""

    def __init__(self, layers: Sequence[torch.nn.Module], cache) -> None:
        self.mods = [layer.linear_attn for layer in layers if getattr(layer, "linear_attn", None) is not None
                     and type(layer.linear_attn).__name__ == "Qwen3_5GatedDeltaNet"]
        self.cache = cache

    def __enter__(self) -> FastLinearAttention:
        for m in self.mods:
            def forward(hidden_states, cache=None, attention_mask=None, _m=m, **kwargs):
                if cache is self.cache and hidden_states.shape[1] == 1:
                    return gated_deltanet_step(_m, cache, hidden_states)
                return type(_m).forward(_m, hidden_states, cache=cache, attention_mask=attention_mask, **kwargs)
            m.forward = forward
        return self

    def __exit__(self, *exc) -> None:
        for m in self.mods:
            m.__dict__.pop("forward", None)


