"""Figures of the tokenizer ablation: code-usage histograms and BEV / decoded BEV / token map of one sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


def plot_ablation(out: Path, val_frames, val_bev: torch.Tensor, tokenizers: dict, cfg) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..viz.sample import bev_composite

    paths = []
    fig, axes = plt.subplots(1, len(tokenizers), figsize=(5 * len(tokenizers), 3.2))
    for ax, (name, _) in zip(np.atleast_1d(axes), tokenizers.items()):
        codes = np.load(out / name / "val_primary_codes.npy").reshape(-1)
        counts = np.sort(np.bincount(codes, minlength=cfg.tokenizer.codebook_size))[::-1]
        ax.bar(np.arange(len(counts)), counts, width=1.0)
        ax.set_yscale("log")
        ax.set_title(f"{name}: {int((counts > 0).sum())}/{len(counts)} codes used")
        ax.set_xlabel("code (sorted by use)")
    axes = np.atleast_1d(axes)
    axes[0].set_ylabel("uses on val")
    fig.tight_layout()
    paths.append(out / "code_usage.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)

    i = int(np.argmax([len(f.boxes) for f in val_frames.frames]))  # the busiest val frame
    bev = val_bev[i:i + 1]
    fig, axes = plt.subplots(2, len(tokenizers) + 1, figsize=(4 * (len(tokenizers) + 1), 8))
    axes[0, 0].imshow(bev_composite(bev[0].numpy(), cfg.bev.channel_names))
    axes[0, 0].set_title("BEV (input)")
    axes[1, 0].axis("off")
    for j, (name, (tok, levels)) in enumerate(tokenizers.items(), start=1):
        with torch.no_grad():
            codes = tok.encode(bev, levels=levels)
            dec = tok.decode(codes, levels=levels)
        axes[0, j].imshow(bev_composite(dec[0].numpy(), cfg.bev.channel_names))
        axes[0, j].set_title(f"decoded: {name}")
        axes[1, j].imshow(codes[0, 0].numpy(), cmap="tab20", interpolation="nearest")
        axes[1, j].set_title("primary token map")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    paths.append(out / "tokens_sample.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    return paths
