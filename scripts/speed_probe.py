"""How well B_t's tokens carry the ego speed: kernel ridge on the one-hot codes, primary level vs all levels.

    python scripts/speed_probe.py RUN/stage2/sft_cache/<train cache>.safetensors [RUN/stage1_residual]

The Stage-2 sample cache holds every training keyframe's current codes (primary (H', W') and the L - 1
residual levels) and its kinematics. For each code set, a kernel ridge regression of the ego speed |v| with
the linear kernel of the per-cell one-hot codes (k(i, j) = number of (level, cell) pairs whose codes agree:
what a model that embeds each token on its own can read linearly) is fitted on the first 80 % of the
keyframes (scene order) and scored by RMSE on the rest; the ridge lambda is chosen by 5-fold
cross-validation on the fitting part only. The mean predictor's RMSE is printed beside it.

With the tokenizer directory, the same ridge on the quantised vectors themselves: q_n = sum of the first l
levels' codebook entries of cell n (linear kernel of the flattened (N, D') grid, and of its mean over the
cells: what a model that reads a linear map of the codebook vectors can read linearly).
"""

from __future__ import annotations

import sys

import numpy as np

from tpsdrive.data.sft_dataset import SFTSamples


def kernel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, C) and (M', C) int codes -> (M, M') count of equal entries."""
    out = np.zeros((len(a), len(b)))
    for c in range(a.shape[1]):
        out += a[:, c][:, None] == b[:, c][None, :]
    return out


def linear_kernel(x: np.ndarray) -> np.ndarray:
    x = x - x[: int(0.8 * len(x))].mean(0)
    k = x @ x.T
    return k / np.trace(k[: int(0.8 * len(x))]) * int(0.8 * len(x))  # unit mean diagonal on the fitting part


def fit_predict(k_train: np.ndarray, y: np.ndarray, k_test: np.ndarray, lam: float) -> np.ndarray:
    mu = y.mean()
    alpha = np.linalg.solve(k_train + lam * np.eye(len(y)), y - mu)
    return k_test @ alpha + mu


def probe(codes: np.ndarray, speed: np.ndarray, k_all: np.ndarray | None = None) -> tuple[float, float]:
    m = len(speed)
    cut = int(0.8 * m)
    k_all = kernel(codes, codes) if k_all is None else k_all
    ktr, ytr = k_all[:cut, :cut], speed[:cut]
    folds = np.array_split(np.arange(cut), 5)
    best = None
    for lam in (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0):
        err = []
        for f in folds:
            keep = np.setdiff1d(np.arange(cut), f)
            pred = fit_predict(ktr[np.ix_(keep, keep)], ytr[keep], ktr[np.ix_(f, keep)], lam)
            err.append(((pred - ytr[f]) ** 2).mean())
        score = float(np.mean(err))
        if best is None or score < best[0]:
            best = (score, lam)
    pred = fit_predict(ktr, ytr, k_all[cut:, :cut], best[1])
    return float(np.sqrt(((pred - speed[cut:]) ** 2).mean())), best[1]


def main() -> None:
    s = SFTSamples.load(sys.argv[1])
    speed = np.hypot(s.kinematics[:, 0], s.kinematics[:, 1])
    m = len(speed)
    primary = s.current_codes.reshape(m, -1)
    residual = s.current_residual_codes.reshape(m, s.current_residual_codes.shape[1], -1)
    cut = int(0.8 * m)
    print(f"{m} keyframes; mean predictor RMSE {np.sqrt(((speed[cut:] - speed[:cut].mean()) ** 2).mean()):.3f} m/s")
    sets = {"primary": primary}
    for lv in range(1, residual.shape[1] + 1):
        sets[f"primary + {lv} residual level(s)"] = np.concatenate([primary, residual[:, :lv].reshape(m, -1)], 1)
    sets["residual levels only"] = residual.reshape(m, -1)
    for name, codes in sets.items():
        rmse, lam = probe(codes, speed)
        print(f"{name:32s} speed RMSE {rmse:.3f} m/s (lambda {lam:g})")
    if len(sys.argv) > 2:
        import torch

        from tpsdrive.tokenizer import AgentCentricTokenizer
        from tpsdrive.training.stage2_sft import resolve_tokenizer_dir

        tok = AgentCentricTokenizer.from_pretrained(str(resolve_tokenizer_dir(sys.argv[2])))
        all_codes = torch.from_numpy(np.concatenate([primary[:, None], residual], 1)).long()  # (M, L, N)
        for lv in range(1, all_codes.shape[1] + 1):
            with torch.no_grad():
                q = tok.quantizer.lookup(all_codes[:, :lv].permute(0, 2, 1)).numpy()  # (M, N, D')
            for what, x in (("grid", q.reshape(m, -1)), ("cell mean", q.mean(1))):
                rmse, lam = probe(None, speed, linear_kernel(x.astype(np.float64)))
                print(f"quantised vectors, {lv} level(s), {what:9s} speed RMSE {rmse:.3f} m/s (lambda {lam:g})")


if __name__ == "__main__":
    main()
