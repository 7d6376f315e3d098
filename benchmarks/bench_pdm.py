"""PDM scoring speed (docs/metrics.md §3): scenes per second on one core and on all cores.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pdm.py --dataroot runs/baselines/data [--split synthetic_val]
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pdm.py --scenes scenes.json
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pdm.py --dataroot runs/baselines/data --navsim-sized --rules navsim-v2

Scenes: a PDM scene file, or exported from a synthetic dataroot's split. The plan scored is the
constant-velocity baseline (8 poses from the ego's current velocity), so nothing is tuned to the
human's own trajectory. Three timings:

- reference: the ground-truth-only part (PDM-Closed proposals tracked + scored, the human's
  sub-scores), 1 process: what a first evaluation of a scene file pays once (then cached);
- cached scoring, 1 process and ``--workers`` processes (default: all cores): what every
  further evaluation pays per scene; the issue's target is >= 20 scenes/s per core;
- the ratio uncached / cached per scene (the saving the cache buys);
- the metric cache built from empty (``metric_cache.build_cache``), 1 process and ``--workers``.

``--navsim-sized`` grows every scene to NAVSIM-like counts before timing: copies of its agents and
lanes (with their drivable polygons) shifted along and across the road until it has ``--agents``
agents and ``--lanes`` lanes, all inside a 100-m disc as navsim's metric cache crops them (the
counts are a guess at the upper end of navtest's, not measured on navtest). ``--rules`` picks the
rule profile (eval/pdm/rules.py).
"""

from __future__ import annotations

import argparse
import copy
import os
import tempfile
import time

import numpy as np

from tpsdrive.eval.pdm.evaluate import references, score_scenes
from tpsdrive.eval.pdm.metric_cache import build_cache
from tpsdrive.eval.pdm.rules import RULE_PROFILES, PROFILE_VERSIONS, rules_config
from tpsdrive.eval.pdm.scene import load_scenes


def navsim_sized(scenes, n_agents: int, n_lanes: int, radius_m: float = 100.0):
    """Copies of the scenes grown to n_agents agents and n_lanes lanes (module docstring); the originals untouched."""
    out = []
    for scene in scenes:
        s = copy.deepcopy(scene)
        k = 1
        while len(s.agents) < n_agents and scene.agents:
            for a in scene.agents[: n_agents - len(s.agents)]:
                b = copy.deepcopy(a)
                b.token = f"{a.token}-copy{k}"
                b.states[:, 0] += 9.0 * k * (-1) ** k  # along the road, alternately ahead and behind
                b.states[:, 1] += 3.7 * ((k % 3) - 1)  # and a lane across
                s.agents.append(b)
            k += 1
        k = 1
        while len(s.lanes) < n_lanes and scene.lanes:
            dx, dy = radius_m * 0.5 * np.cos(2.4 * k), radius_m * 0.5 * np.sin(2.4 * k)
            for ln in scene.lanes[: n_lanes - len(s.lanes)]:
                c = copy.deepcopy(ln)
                c.token, c.on_route, c.light = f"{ln.token}-copy{k}", False, None
                c.centerline[:, 0] += dx
                c.centerline[:, 1] += dy
                c.polygon = c.polygon + np.array([dx, dy])
                s.lanes.append(c)
                s.drivable_area.append((c.polygon.copy(), []))
            k += 1
        out.append(s)
    return out


def cv_plans(scenes) -> dict[str, np.ndarray]:
    t = 0.5 * np.arange(1, 9)
    out = {}
    for s in scenes:
        v = s.ego.velocity
        xy = v[None, :] * t[:, None]
        out[s.token] = np.column_stack([xy, np.full(8, np.arctan2(v[1], v[0]) if np.hypot(*v) > 0.5 else 0.0)])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default=None, help="a tpsdrive.pdm_scenes/1 file")
    ap.add_argument("--dataroot", default=None, help="a synthetic dataroot to export scenes from")
    ap.add_argument("--split", default="synthetic_val")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--version", default="v2", choices=("v1", "v2"))
    ap.add_argument("--rules", default="project", choices=RULE_PROFILES)
    ap.add_argument("--navsim-sized", action="store_true", help="grow every scene to --agents / --lanes")
    ap.add_argument("--agents", type=int, default=80)
    ap.add_argument("--lanes", type=int, default=120)
    args = ap.parse_args()
    if args.version not in PROFILE_VERSIONS[args.rules]:
        ap.error(f"--rules {args.rules} scores --version {PROFILE_VERSIONS[args.rules][0]}")
    if args.scenes:
        scenes = load_scenes(args.scenes)
    elif args.dataroot:
        from tpsdrive.eval.pdm.export import export_scenes

        scenes = export_scenes(args.dataroot, args.split)
    else:
        ap.error("give --scenes or --dataroot")
    if args.navsim_sized:
        scenes = navsim_sized(scenes, args.agents, args.lanes)
    n = len(scenes)
    plans = cv_plans(scenes)
    cfg = rules_config(args.rules)
    print(f"{n} scenes, {np.mean([len(s.agents) for s in scenes]):.0f} agents and "
          f"{np.mean([len(s.lanes) for s in scenes]):.0f} lanes per scene on average; "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}; {args.rules} rules")

    t0 = time.perf_counter()
    refs = references(scenes, cfg, workers=1)
    t_ref = time.perf_counter() - t0
    print(f"reference (GT only, 1 process):   {t_ref:7.2f} s  {n / t_ref:7.1f} scenes/s")

    rates = {}
    for workers in sorted({1, args.workers}):
        t0 = time.perf_counter()
        res = score_scenes(scenes, plans, args.version, cfg, workers=workers, refs=refs)
        dt = time.perf_counter() - t0
        rates[workers] = n / dt
        print(f"cached scoring, {workers} process(es): {dt:7.2f} s  {n / dt:7.1f} scenes/s "
              f"({n / dt / workers:.1f} per process); {args.version} score {res['epdms' if args.version == 'v2' else 'pdms']:.4f}")
    uncached = 1.0 / (1.0 / rates[1] + t_ref / n)
    print(f"uncached (reference + agent), 1 process: {uncached:7.1f} scenes/s; cached / uncached = {rates[1] / uncached:.1f}x")
    print(f"target >= 20 scenes/s per core: {'met' if rates[1] >= 20 else 'NOT met'} ({rates[1]:.1f} on one core); "
          f"scaling {rates[max(rates)] / rates[1]:.2f}x on {max(rates)} processes")
    built = {}
    for workers in sorted({1, args.workers}):
        with tempfile.TemporaryDirectory() as tmp:
            _, report = build_cache(scenes, tmp, cfg, args.rules, workers)
        built[workers] = n / report.runtime_s
        print(f"metric cache from empty, {workers} process(es): {report.runtime_s:7.2f} s  {built[workers]:7.1f} scenes/s "
              f"({report.written} written, {report.failed} failed)")
    print(f"metric cache scaling {built[max(built)] / built[1]:.2f}x on {max(built)} processes")


if __name__ == "__main__":
    main()
