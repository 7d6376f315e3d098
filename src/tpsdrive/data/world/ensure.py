"""Generate the synthetic world for a config unless that exact world is already on disk."""

from __future__ import annotations

import json
import time
from pathlib import Path
from ...fileio import atomic_json

STAMP = "tpsdrive_world.json"


def ensure_world(cfg, dataroot: str | Path) -> float:
    """Generate `cfg.data.n_scenes` scenes of `cfg.world` into `dataroot` unless a stamp says the same
    config produced what is there; returns the seconds spent (0 = reused).

    The stamp is removed before (re)generating and written atomically after success, so an
    interrupted run is never mistaken for a finished one.
    """
    from ...configio import to_dict
    from .generate import generate

    dataroot = Path(dataroot)
    stamp = dataroot / STAMP
    wanted = {"n_scenes": cfg.data.n_scenes, "seed": cfg.data.seed, "world": to_dict(cfg.world)}
    if stamp.is_file() and json.loads(stamp.read_text()) == wanted:
        print(f"[world] already generated in {dataroot} (same config): reusing it")
        return 0.0
    stamp.unlink(missing_ok=True)
    t = time.perf_counter()
    print(f"[world] generating {cfg.data.n_scenes} synthetic scenes into {dataroot}")
    generate(str(dataroot), cfg.data.n_scenes, seed=cfg.data.seed, cfg=cfg.world, workers=cfg.data.workers,
             progress=True, overwrite=True)
    atomic_json(stamp, wanted)
    return time.perf_counter() - t
