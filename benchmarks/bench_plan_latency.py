"""Planning latency per sample: prefill, scene, world-token decode, residual heads, diffusion; cache vs no cache.

    .venv/bin/python benchmarks/bench_plan_latency.py                      # both families, both rows, 2 threads
    .venv/bin/python benchmarks/bench_plan_latency.py --family qwen3_5 --threads 1 --full-no-cache

Rows (tiny random backbone: the demo's 4 layers x 256 wide, `VLMConfig().tiny`):
    demo    K = 512 codes (configs/demo.yaml), N = 625 world tokens (25 x 25), prompt = 6 cameras
            at 256 x 144 (the demo's capture size) + the current BEV as 625 codes + command
    paper   the same with the paper's K = 8,192 primary codes (N = 625 as in the paper)
Random weights: the constrained decoder forces the structure, so every run decodes a full
scene span (budget `--max-scene-tokens`), N world codes and the action prompt.

Measured per row and family, batch `--batch` (per-sample numbers divide by it):
    prefill        one pass of ViT + LM over the prompt into the static cache
    scene          the scene-span steps (+ `</scene>`, `<world>`)
    world decode   the N world-token steps with the cache (the lean loop of tpsdrive.vlm.decoding)
    no-cache       the same N steps recomputing the whole prefix each step (`use_cache=False`). Full
                   runs take minutes at N = 625 (each step is a forward over ~2,300 tokens), so by
                   default the per-step cost is timed at 5 prefix lengths spanning the world span
                   and integrated over the N steps (linear interpolation); `--full-no-cache` runs
                   the real thing.
    generate       transformers' `generate` (cache on, unconstrained, N new tokens, greedy) for scale
    residual       3 K_res-way linear heads g_l on the world hidden states (B, N, D)
    diffusion      `DiffusionPlanner.sample` (DDIM, its default 10 steps) on f_t
Times are the best of `--repeats` runs (the CPU may be shared); the median is printed beside.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np
import torch
from PIL import Image

from tpsdrive.vlm import IMAGE_PLACEHOLDER, VLMConfig, bev_token, build_backbone
from tpsdrive.vlm.decoding import ConstrainedDecoder, DecodingConfig
from tpsdrive.vlm.decoding.fast_paths import MergedLoRA
from tpsdrive.vlm.decoding.steppers import RecomputeStepper

ROWS = {"demo": 512, "paper": 8192}
N_WORLD = 625
N_CAMERAS, CAM_W, CAM_H = 6, 256, 144
RESIDUAL_LEVELS, RESIDUAL_CODES = 3, 512


def best(times: list[float]) -> str:
    return f"{min(times) * 1e3:8.1f} ms (median {statistics.median(times) * 1e3:.1f})"


def prompt_batch(bb, batch: int, k: int):
    rng = np.random.default_rng(0)
    texts, images = [], []
    for b in range(batch):
        codes = "".join(bev_token(int(c)) for c in rng.integers(0, k, N_WORLD))
        texts.append(IMAGE_PLACEHOLDER * N_CAMERAS + f"<bev>{codes}</bev> Navigation command: turn left" + "." * b
                     + "<scene>")
        images += [Image.fromarray((rng.random((CAM_H, CAM_W, 3)) * 255).astype(np.uint8)) for _ in range(N_CAMERAS)]
    return bb.processor(texts, images=images)


def no_cache_estimate(dec, batch, out, cfg: DecodingConfig, points: int = 5) -> float:
    """Seconds of the N world steps without a cache: one recompute step timed at `points` prefix lengths, integrated."""
    bb = dec.bb
    t, s = out.prompt_length, int(out.scene_lengths.max())
    ids, mask = out.sequences, out.attention_mask.clone()
    mask[:, t:] = 1
    positions, _ = bb.rope_index(ids[:, :t], batch["image_grid_thw"], mask[:, :t])
    start = positions.masked_fill(~mask[:, :t].bool()[None], 0).amax(dim=(0, 2)) + 1
    g = ids.shape[1] - t
    positions = torch.cat([positions, (start[:, None] + torch.arange(g))[None].expand(3, ids.shape[0], -1)], 2)
    stepper = RecomputeStepper(bb, ids[:, :t], mask[:, :t], positions, batch["pixel_values"], batch["image_grid_thw"],
                                None, g)
    stepper.ids[:, t:] = ids[:, t:]
    first, last = t + s + 2, t + s + 2 + dec.num_world_tokens  # prefix lengths of the first and the last world step
    lengths = np.linspace(first, last, points).round().astype(int)
    costs = []
    with torch.no_grad(), MergedLoRA(bb.hf_model.model.language_model, cfg.merge_lora):
        bb.eval()
        stepper._run(int(lengths[0]))  # warm-up
        for n in lengths:
            t0 = time.perf_counter()
            stepper._run(int(n))
            costs.append(time.perf_counter() - t0)
    steps = np.arange(first, last)
    return float(np.interp(steps, lengths, costs).sum())


def run_row(family: str, row: str, args) -> dict:
    k = ROWS[row]
    bb = build_backbone(VLMConfig(family=family), num_codes=k)
    bb.eval()
    d = bb.hidden_size
    t0 = time.perf_counter()
    dec = ConstrainedDecoder(bb, N_WORLD)
    tables_s = time.perf_counter() - t0
    batch = prompt_batch(bb, args.batch, k)
    keys = ("input_ids", "attention_mask", "pixel_values", "image_grid_thw")
    inputs = {key: batch[key] for key in keys}
    cfg = DecodingConfig(max_scene_tokens=args.max_scene_tokens, merge_lora=not args.no_merge_lora)
    dec.generate(**inputs, config=cfg)  # warm-up
    runs = [dec.generate(**inputs, config=cfg) for _ in range(args.repeats)]
    out = runs[0]
    tm = {p: [r.timings[p] / args.batch for r in runs] for p in ("prefill", "scene", "world", "tail")}
    total = [sum(r.timings.values()) / args.batch for r in runs]

    if args.full_no_cache:
        nc = dec.generate(**inputs, config=DecodingConfig(max_scene_tokens=args.max_scene_tokens, use_cache=False,
                                                          merge_lora=not args.no_merge_lora))
        assert torch.equal(nc.generated, out.generated), "no-cache decode differs from the cached one"
        no_cache = nc.timings["world"] / args.batch
        no_cache_how = "measured"
    else:
        no_cache = no_cache_estimate(dec, batch, out, cfg) / args.batch
        no_cache_how = "estimated from 5 timed steps"

    heads = torch.nn.ModuleList(torch.nn.Linear(d, RESIDUAL_CODES) for _ in range(RESIDUAL_LEVELS))
    res_t = []
    with torch.no_grad():
        for _ in range(args.repeats + 1):
            t0 = time.perf_counter()
            _ = torch.stack([h(out.world_hidden).argmax(-1) for h in heads], 1)  # (B, L-1, N)
            res_t.append((time.perf_counter() - t0) / args.batch)
    diff_t, planner_desc = [], "n/a"
    try:
        from tpsdrive.planner import DiffusionPlanner, PlannerConfig

        pcfg = PlannerConfig(cond_dim=d)
        planner = DiffusionPlanner(pcfg).eval()
        planner.fit_normalizer(torch.randn(64, pcfg.horizon, 3))
        cond, cmask = out.condition()
        with torch.no_grad():
            for _ in range(args.repeats + 1):
                t0 = time.perf_counter()
                planner.sample(cond, cmask, generator=torch.Generator().manual_seed(0))
                diff_t.append((time.perf_counter() - t0) / args.batch)
        planner_desc = (f"d_model {pcfg.d_model}, {pcfg.n_layers} layers, DDIM {pcfg.num_inference_steps} steps, "
                        f"cond {tuple(cond.shape[1:])}")
    except ImportError as e:  # the planner package is optional here
        planner_desc = f"unavailable ({e})"

    gen_t = None
    if not args.skip_generate:
        with torch.no_grad():
            t0 = time.perf_counter()
            g = bb.model.generate(**inputs, max_new_tokens=N_WORLD, min_new_tokens=N_WORLD, do_sample=False)
            gen_t = (time.perf_counter() - t0) / args.batch
        assert g.shape[1] - inputs["input_ids"].shape[1] == N_WORLD

    world_best = min(tm["world"])
    print(f"\n== {family} / {row}: K={k}, N={N_WORLD}, D={d}, batch {args.batch}, prompt {out.prompt_length} tokens "
          f"({inputs['pixel_values'].shape[0]} patches), scene {int(out.scene_lengths.max())} tokens, "
          f"threads {torch.get_num_threads()}, LoRA {'merged' if cfg.merge_lora else 'live'}")
    print(f"  tables (once per tokenizer)  {tables_s * 1e3:8.1f} ms")
    print(f"  prefill                      {best(tm['prefill'])}")
    print(f"  scene span                   {best(tm['scene'])}  ({int(out.scene_lengths.max()) + 2} steps)")
    print(f"  world decode, cache          {best(tm['world'])}  ({world_best / N_WORLD * 1e3:.2f} ms/token)")
    print(f"  world decode, no cache       {no_cache * 1e3:8.1f} ms  ({no_cache_how}; {no_cache / N_WORLD * 1e3:.1f} "
          f"ms/token)")
    print(f"  ratio no-cache / cache       {no_cache / world_best:8.1f} x")
    if gen_t is not None:
        print(f"  transformers generate        {gen_t * 1e3:8.1f} ms  (N new tokens, cache, unconstrained, incl. its "
              "prefill)")
    print(f"  residual heads (x{RESIDUAL_LEVELS})         {best(res_t)}")
    if diff_t:
        print(f"  diffusion planner            {best(diff_t)}  ({planner_desc})")
    print(f"  reasoning total (cached)     {best(total)}")
    return {"world_s": world_best, "no_cache_s": no_cache, "generate_s": gen_t}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", nargs="+", default=["qwen3_5", "qwen3_vl"])
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-scene-tokens", type=int, default=100)
    ap.add_argument("--full-no-cache", action="store_true", help="run the whole no-cache decode (minutes)")
    ap.add_argument("--skip-generate", action="store_true")
    ap.add_argument("--no-merge-lora", action="store_true", help="decode with the LoRA adapters live")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    results = {}
    for family in args.family:
        for row in args.rows:
            results[(family, row)] = run_row(family, row, args)
    print("\nTargets: cache >= 10x faster than recomputing at N = 625; N = 625 world decode at batch 1 <= 2 s (2 cores).")
    for (family, row), r in results.items():
        print(f"  {family:9s} {row:6s} world {r['world_s']:.2f} s  {'OK ' if r['world_s'] <= 2 else 'MISS'}   "
              f"ratio {r['no_cache_s'] / r['world_s']:.1f}x  {'OK' if r['no_cache_s'] >= 10 * r['world_s'] else 'MISS'}")


if __name__ == "__main__":
    main()
