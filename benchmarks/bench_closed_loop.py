"""Cost of the closed loop apart from the model's: simulated seconds per wall second per core.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_closed_loop.py [--scenes 3] [--mode reactive]

For each of the first N standard scenes (closedloop/scenarios.py) it times, in the same run and process:
- reference: the generator's own simulation of the scene (`TrafficSimulator.run`, the expert driving,
  states recorded), the cost of the world alone;
- the loop with the constant-velocity + yaw-rate planner (`run_closed_loop`: a plan every 0.5 s, the
  tracker, the referee's checks every 0.1 s, the world reacting to the ego), the planner's own time
  subtracted.
It prints simulated s per wall s (one process; run it with OMP_NUM_THREADS=1 for "per core") for both
and their ratio (loop / reference: what the loop's tracking and scoring cost on top of simulating).
"""

from __future__ import annotations

import argparse
import time

from tpsdrive.closedloop.loop import AgentPlanner, run_closed_loop
from tpsdrive.closedloop.scenarios import standard_scenarios
from tpsdrive.constants import SIM_HZ
from tpsdrive.data.world.scenario import _attribute
from tpsdrive.eval.baselines import ConstantVelocityAgent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--mode", default="reactive", choices=("reactive", "log_replay"))
    args = ap.parse_args()
    planner = AgentPlanner(ConstantVelocityAgent(yaw_rate=True))
    sim_s = ref_wall = loop_wall = 0.0
    for spec in standard_scenarios(args.scenes):
        start = spec.build()  # the logged run is simulated (and cached) here, outside the timings
        n = start.scenario.n_steps
        ref = spec.build()
        t0 = time.perf_counter()
        ref.sim.run(n, ref.rng, _attribute)
        ref_wall += time.perf_counter() - t0
        t0 = time.perf_counter()
        rollout = run_closed_loop(start, planner, args.mode)
        loop_wall += time.perf_counter() - t0 - rollout.planner_seconds
        sim_s += (n - 1) / SIM_HZ
    ref_rate, loop_rate = sim_s / ref_wall, sim_s / loop_wall
    print(f"{args.scenes} scenes, {sim_s:.0f} simulated s ({args.mode})")
    print(f"reference (generator's simulation): {ref_rate:6.1f} simulated s / wall s")
    print(f"closed loop, planner time excluded: {loop_rate:6.1f} simulated s / wall s")
    print(f"ratio loop / reference: {loop_rate / ref_rate:.2f}")


if __name__ == "__main__":
    main()
