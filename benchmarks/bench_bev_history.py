"""Cost of the temporal BEV: `reader[i]` with and without `bev.history`, in the same run.

    tpsdrive generate --config configs/demo.yaml --out /tmp/world --scenes 2
    .venv/bin/python benchmarks/bench_bev_history.py --dataroot /tmp/world [--config configs/demo.yaml]

Reads every keyframe of the dataroot (all scenes) through `make_reader` twice per setting (history
off: the preset with `bev.history.enabled=false`; on: the preset) and prints the best mean ms per
`reader[i]` (cameras, boxes, map and BEV included) and per BEV alone (``reader[i]`` minus a reader
without a BEV source), with the channel count.
"""

from __future__ import annotations

import argparse
import time

from tpsdrive.config import load_config
from tpsdrive.data.datasets import make_reader


def mean_ms(reader, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(len(reader)):
            reader[i]
        best = min(best, (time.perf_counter() - t0) / len(reader))
    return best * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--config", default="configs/demo.yaml")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    readers = {name: make_reader(load_config(args.config, sets), args.dataroot, None)
               for name, sets in (("off", ["bev.history.enabled=false"]), ("on", []))}
    bare = make_reader(load_config(args.config), args.dataroot, None)
    bare.bev_source = None
    t_bare = mean_ms(bare, args.repeats)
    grid = load_config(args.config).bev.grid
    print(f"{len(bare)} keyframes, grid {grid.height} x {grid.width}; reader[i] without a BEV: {t_bare:.1f} ms")
    for name, reader in readers.items():
        t = mean_ms(reader, args.repeats)
        c = len(reader.bev_source.channel_names)
        print(f"history {name:3s} ({c} channels): reader[i] {t:6.1f} ms, of which the BEV {t - t_bare:5.1f} ms")


if __name__ == "__main__":
    main()
