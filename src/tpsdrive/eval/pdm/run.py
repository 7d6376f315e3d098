"""The PDM commands: `tpsdrive eval pdm` (score a trajectory file) and `tpsdrive eval pdm-cache` (the metric cache).

Both read a ``tpsdrive.pdm_scenes/1`` file, take the rules by profile name (``rules.py``) and keep the
ground-truth-only part of every scene in the metric cache (``metric_cache.py``; default directory
``<scenes file>.pdm_cache``), so scoring a second trajectory file on the same scenes pays for the agent only.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from ...fileio import atomic_json
from .evaluate import references, score_scenes
from .metric_cache import CacheReport, build_cache, default_cache_dir
from .rules import check_rules_version, rules_config
from .scene import load_scenes, load_trajectories


def run_pdm_cache(scenes_path: str, rules: str = "project", cache_dir: str | None = None, workers: int = 1,
                  backend: str = "processes", ray_address: str | None = None) -> CacheReport:
    """`tpsdrive eval pdm-cache`: compute (or complete) the metric cache of a scene file; the report of what it did."""
    scenes = load_scenes(scenes_path)
    _, report = build_cache(scenes, cache_dir or default_cache_dir(scenes_path), rules_config(rules), rules,
                            workers, backend, ray_address)
    return report


def run_eval_pdm(scenes_path: str, trajectories_path: str, version: str, out_path: str | None,
                 workers: int = 1, use_cache: bool = True, rules: str = "project",
                 cache_dir: str | None = None) -> dict:
    """`tpsdrive eval pdm`: score a trajectory file on a scene file under a rule profile, write JSON.

    The references come from the metric cache (computed and written where missing) unless use_cache is off.
    """
    check_rules_version(rules, version)
    t0 = time.perf_counter()
    scenes = load_scenes(scenes_path)
    plans = load_trajectories(trajectories_path)
    cfg = rules_config(rules)
    directory = Path(cache_dir) if cache_dir else default_cache_dir(scenes_path)
    cache = None
    if use_cache:
        refs, report = build_cache(scenes, directory, cfg, rules, workers)
        report.check(scenes_path)
        cache = {"dir": os.path.abspath(directory), "written": report.written, "reused": report.reused}
    else:
        refs = references(scenes, cfg, workers)
    result = score_scenes(scenes, plans, version, cfg=cfg, workers=workers, refs=refs)
    result["runtime_s"] = time.perf_counter() - t0
    result["rules"], result["metric_cache"] = rules, cache
    result["scenes_file"], result["trajectories_file"] = os.path.abspath(scenes_path), os.path.abspath(trajectories_path)
    if out_path:
        atomic_json(out_path, result, indent=1)
    return result
