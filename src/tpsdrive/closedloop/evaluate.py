"""`tpsdrive eval closed-loop`: one planner over a scenario set, one JSON, a markdown table, a picture per scene.

    results = evaluate_planner("cv_yaw", scenario_set("standard"), out_dir, mode="reactive", workers=2)

Writes into `out_dir`:
    results.json   {"planner", "mode", "scenarios", "rollouts": [per scene: metrics.py's RolloutMetrics +
                    the scene's description, duration, seeds, planner / world seconds], "aggregate": {...},
                    "runtime_s"}; written once, atomically, after every scene has run
    table.md       one row per scene and the mean (the README's closed-loop table is assembled from these)
    <scene>.png    top-down: drivable area, lanes, the expert's logged path (dashed), the driven path
                   (coloured by speed), a plan every 2 s, infractions, and every object's box (vehicles
                   blue, pedestrians red, static grey, the ego black) at the first infraction (else at the end)
    <scene>.gif    with gifs=True (`--gif`): the rollout animated, a frame every 0.5 s (boxes, the path so far,
                   the plan made then)

Aggregate: mean driving score and route completion over scenes, at-fault collisions by kind, red
lights, off-road and wrong-way seconds summed, at-fault collisions per km driven, and the mean over
scenes of each rollout's mean PDMS / EPDMS along it.

Planners by name (`PLANNERS`): expert, stop, route (blind route follower), cv, cv_yaw and ego_mlp (the
open-loop baselines; ego_mlp is fitted on `--dataroot`'s training split first, as `eval baselines`
fits it), tps_drive (a trained run, `--checkpoint`; its BEV rendered from the simulator's state by
closedloop/sensing.py), pdm_closed (closedloop/pdm.py: NAVSIM's rule-based reference planner on PDM
scenes built from the record so far). Every rollout also gets the PDMS / EPDMS of its plans along it
(closedloop/pdm.py `per_step_scores`; `pdm=False` skips them).
"""

from __future__ import annotations

import json
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ..fileio import atomic_text
from ..frames import box_corners_2d, ego_footprint
from .loop import MODES, AgentPlanner, ClosedLoopPlanner, Rollout, run_closed_loop
from .metrics import PENALTIES
from .planners import ExpertPlanner, RoutePlanner, StopPlanner
from .scenarios import CASES, ScenarioSpec, named_scenarios, standard_scenarios

__all__ = ["PLANNERS", "SCENARIO_SETS", "evaluate_planner", "make_planner", "scenario_set"]

PLANNERS = ("expert", "stop", "route", "cv", "cv_yaw", "ego_mlp", "tps_drive", "pdm_closed")
SCENARIO_SETS = ("standard", "named", "all")


def scenario_set(name: str, n_standard: int = 12, duration_s: float | None = None) -> list[ScenarioSpec]:
    """The scenes of a set, or of named cases given as 'case[,case...]' (scenarios.py CASES); duration_s shortens
    (or lengthens) the standard scenes (the named ones keep 20 s)."""
    if name not in SCENARIO_SETS:
        cases = [c.strip() for c in name.split(",") if c.strip()]
        if not cases or not set(cases) <= set(CASES):
            raise ValueError(f"closed loop: --scenarios {name!r}, expected one of {SCENARIO_SETS} or named cases "
                             f"'case[,case...]' of {list(CASES)}")
        return named_scenarios(cases=cases)
    out = []
    if name in ("standard", "all"):
        out += standard_scenarios(n_standard, duration_s=duration_s)
    if name in ("named", "all"):
        out += named_scenarios()
    return out


def make_planner(name: str, dataroot: str | None = None, checkpoint: str | None = None) -> ClosedLoopPlanner:
    """A planner by name (module docstring); ego_mlp needs the dataroot it is fitted on, tps_drive its checkpoint."""
    from ..eval.baselines import ConstantVelocityAgent, EgoStatusMLPAgent

    if name not in PLANNERS:
        raise ValueError(f"closed loop: --planner {name!r}, expected one of {PLANNERS}")
    if name == "pdm_closed":
        from .pdm import PDMClosedPlanner

        return PDMClosedPlanner(tempfile.mkdtemp(prefix="tpsdrive-pdm-closed-"))
    if name == "tps_drive":
        if checkpoint is None:
            raise ValueError("closed loop: --planner tps_drive needs --checkpoint (a Stage-2/3 run dir)")
        from .sensing import TPSDrivePlanner

        return TPSDrivePlanner(checkpoint)
    if name == "expert":
        return ExpertPlanner()
    if name == "stop":
        return StopPlanner()
    if name == "route":
        return RoutePlanner()
    if name in ("cv", "cv_yaw"):
        return AgentPlanner(ConstantVelocityAgent(yaw_rate=name == "cv_yaw"))
    if dataroot is None:
        raise ValueError("closed loop: --planner ego_mlp is fitted on a dataset's training split; pass --dataroot")
    from ..config import load_config
    from ..data.datasets import make_reader

    cfg = load_config(None, [])
    return AgentPlanner(EgoStatusMLPAgent.fitted(make_reader(cfg, dataroot, cfg.data.train_split)))


def _run_one(args) -> tuple[dict, Rollout]:
    spec, planner, mode, pdm = args
    t0 = time.perf_counter()
    rollout = run_closed_loop(spec.build(), planner, mode)
    row = rollout.to_dict()
    row["wall_seconds"] = time.perf_counter() - t0
    if pdm:
        from .pdm import per_step_scores

        t1 = time.perf_counter()
        with tempfile.TemporaryDirectory() as work:
            steps = per_step_scores(rollout.scenario, rollout.record, rollout.lights, rollout.plans_local, work)
        row["pdms_along"] = float(np.mean([r["v1_pdms"] for r in steps])) if steps else float("nan")
        row["epdms_along"] = float(np.mean([r["v2_epdms"] for r in steps])) if steps else float("nan")
        row["pdm_steps"] = steps
        row["pdm_seconds"] = time.perf_counter() - t1
    # what the pictures draw: every 0.5 s the others' boxes (the record itself is large and stays here)
    rollout.frames = {k: boxes for k, (_, boxes) in enumerate(rollout.record.rows) if k % FRAME_EVERY == 0}
    rollout.frames[len(rollout.record.rows) - 1] = rollout.record.rows[-1][1]
    rollout.record = rollout.lights = rollout.scenario = None
    return row, rollout


def _mean_of(rows: list[dict], key: str) -> float:
    values = [r[key] for r in rows if np.isfinite(r.get(key, np.nan))]
    return float(np.mean(values)) if values else float("nan")


def aggregate(rows: list[dict]) -> dict:
    km = sum(r["progress_m"] for r in rows) / 1000.0
    at_fault = {k: int(sum(r["collisions"][k] for r in rows)) for k in ("pedestrian", "vehicle", "static")}
    return {"scenes": len(rows), "driving_score": float(np.mean([r["driving_score"] for r in rows])),
            "route_completion": float(np.mean([r["route_completion"] for r in rows])),
            "collisions": at_fault, "collisions_per_km": sum(at_fault.values()) / km if km > 0 else float("nan"),
            "red_lights": int(sum(r["red_lights"] for r in rows)),
            "off_road_s": float(sum(r["off_road_s"] for r in rows)),
            "wrong_way_s": float(sum(r["wrong_way_s"] for r in rows)),
            "timeouts": int(sum(r["timeout"] for r in rows)), "km": km,
            "pdms_along": _mean_of(rows, "pdms_along"), "epdms_along": _mean_of(rows, "epdms_along"),
            "simulated_s": float(sum(r["duration_s"] for r in rows)),
            "wall_s": float(sum(r["wall_seconds"] for r in rows))}


def markdown_table(planner: str, mode: str, rows: list[dict], agg: dict) -> str:
    lines = [f"Closed loop, {mode}: {planner}", "",
             "| scene | DS | RC | collisions at fault (ped / veh / static) | red lights | off-road s | wrong-way s |"
             " max jerk | PDMS / EPDMS along | description |",
             "|:---|---:|---:|---:|---:|---:|---:|---:|---:|:---|"]
    for r in rows:
        c = r["collisions"]
        lines.append(f"| {r['scene']} | {r['driving_score']:.3f} | {r['route_completion']:.3f} | {c['pedestrian']} / "
                     f"{c['vehicle']} / {c['static']} | {r['red_lights']} | {r['off_road_s']:.1f} | {r['wrong_way_s']:.1f}"
                     f" | {r['max_jerk']:.1f} | {_pdm_cell(r)} | {r['description']} |")
    c = agg["collisions"]
    lines.append(f"| **mean / total ({agg['scenes']})** | **{agg['driving_score']:.3f}** | **{agg['route_completion']:.3f}**"
                 f" | {c['pedestrian']} / {c['vehicle']} / {c['static']} | {agg['red_lights']} | {agg['off_road_s']:.1f} |"
                 f" {agg['wrong_way_s']:.1f} | | {_pdm_cell(agg)} | {agg['km']:.2f} km driven |")
    lines += ["", "DS = route completion x " + ", ".join(f"{k} {v}" for k, v in PENALTIES.items()) + " per infraction "
              "(CARLA Leaderboard 2.0 penalties; closedloop/metrics.py)."]
    return "\n".join(lines) + "\n"


def _pdm_cell(r: dict) -> str:
    p, e = r.get("pdms_along", float("nan")), r.get("epdms_along", float("nan"))
    return "—" if not np.isfinite(p) else f"{100 * p:.1f} / {100 * e:.1f}"


FRAME_EVERY = 5  # steps between the GIF's frames (0.5 s, the replanning period)
KIND_COLOURS = {"vehicle": "tab:blue", "pedestrian": "tab:red", "static": "0.45"}


def _draw_boxes(ax, boxes, ego_state: np.ndarray) -> list:
    """The others' boxes (coloured by kind) and the ego's (black) at one step; -> the artists."""
    from matplotlib.patches import Polygon as Patch

    artists = []
    corners = box_corners_2d(boxes.xy[:, 0], boxes.xy[:, 1], boxes.length, boxes.width, boxes.yaw)
    for c, kind in zip(corners, boxes.kind):
        artists.append(ax.add_patch(Patch(c, closed=True, fc=KIND_COLOURS.get(str(kind), "0.45"), ec="none",
                                          alpha=0.75, zorder=3)))
    ego = ego_footprint(ego_state[0], ego_state[1], ego_state[2])
    artists.append(ax.add_patch(Patch(ego, closed=True, fc="k", ec="none", zorder=6)))
    return artists


def _background(ax, rollout: Rollout) -> None:
    road = rollout.road
    for g in getattr(road.drivable, "geoms", [road.drivable]):
        ax.fill(*g.exterior.xy, color="0.88", zorder=0)
    for lane in road.lanes.values():
        xy = lane.path.polyline(1.0)
        ax.plot(xy[:, 0], xy[:, 1], color="0.7", lw=0.5, zorder=1)
    ax.plot(rollout.expert[:, 0], rollout.expert[:, 1], "k--", lw=1.2, label="expert (logged)", zorder=3)


def _frame_step(rollout: Rollout) -> int:
    """The step the still picture shows the objects at: the recorded frame nearest the first infraction, else the
    last step."""
    frames = sorted(rollout.frames)
    events = rollout.metrics.events
    if events:
        k = int(round(events[0]["t"] * 10))
        return min(frames, key=lambda f: abs(f - k))
    return frames[-1]


def _limits(ax, rollout: Rollout, pad: float = 25.0) -> None:
    lo = np.minimum(rollout.ego[:, :2].min(0), rollout.expert[:, :2].min(0)) - pad
    hi = np.maximum(rollout.ego[:, :2].max(0), rollout.expert[:, :2].max(0)) + pad
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")


def picture(rollout: Rollout, path: Path) -> None:
    """The top-down picture of one rollout (module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    _background(ax, rollout)
    if rollout.frames:
        k = _frame_step(rollout)
        _draw_boxes(ax, rollout.frames[k], rollout.ego[k])
        ax.text(0.99, 0.01, f"objects at t = {k / 10:.1f} s", transform=ax.transAxes, ha="right", fontsize=7)
    sc = ax.scatter(rollout.ego[:, 0], rollout.ego[:, 1], c=rollout.ego[:, 3], s=4, cmap="viridis", zorder=4,
                    label="driven")
    for k, plan in rollout.plans[::4]:
        ax.plot(plan[:, 0], plan[:, 1], color="tab:orange", lw=0.8, alpha=0.8, zorder=2)
    for e in rollout.metrics.events:
        k = min(int(round(e["t"] * 10)), len(rollout.ego) - 1)
        ax.plot(rollout.ego[k, 0], rollout.ego[k, 1], "rx", ms=9, mew=2, zorder=5)
        ax.annotate(e["type"], rollout.ego[k, :2], color="r", fontsize=7)
    _limits(ax, rollout)
    m = rollout.metrics
    ax.set_title(f"{rollout.scene} ({rollout.mode}): {rollout.planner}\nDS {m.driving_score:.2f}, RC "
                 f"{m.route_completion:.2f}", fontsize=9)
    fig.colorbar(sc, ax=ax, shrink=0.6, label="speed (m/s)")
    ax.legend(loc="lower left", fontsize=7)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def animation(rollout: Rollout, path: Path) -> None:
    """An animated GIF of one rollout: a frame every 0.5 s with the objects' boxes, the ego (black), the path
    driven so far (green) and the plan made then (orange), 2 frames a second (matplotlib's Pillow writer)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import PillowWriter

    plans = dict(rollout.plans)
    fig, ax = plt.subplots(figsize=(6, 6))
    _background(ax, rollout)
    _limits(ax, rollout)
    writer = PillowWriter(fps=2)
    with writer.saving(fig, str(path), dpi=70):
        for k in sorted(rollout.frames):
            artists = _draw_boxes(ax, rollout.frames[k], rollout.ego[k])
            artists += ax.plot(rollout.ego[: k + 1, 0], rollout.ego[: k + 1, 1], color="tab:green", lw=1.5, zorder=4)
            if k in plans:
                artists += ax.plot(plans[k][:, 0], plans[k][:, 1], color="tab:orange", lw=1.5, zorder=5)
            ax.set_title(f"{rollout.scene}: {rollout.planner}, t = {k / 10:.1f} s", fontsize=9)
            writer.grab_frame()
            for a in artists:
                a.remove()
    plt.close(fig)


def evaluate_planner(name: str, specs: list[ScenarioSpec], out_dir: str | Path, mode: str = "reactive",
                     workers: int = 1, dataroot: str | None = None, pictures: bool = True,
                     checkpoint: str | None = None, pdm: bool = True, gifs: bool = False) -> dict:
    """Run `name` on every scene (in parallel over `workers` processes) and write the outputs (module docstring)."""
    if mode not in MODES:
        raise ValueError(f"closed loop: --mode {mode!r}, expected one of {MODES}")
    planner = make_planner(name, dataroot, checkpoint)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    jobs = [(spec, planner, mode, pdm) for spec in specs]
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            done = list(pool.map(_run_one, jobs))
    else:
        done = [_run_one(job) for job in jobs]
    rows = [row for row, _ in done]
    agg = aggregate(rows)
    for _, rollout in done:
        if pictures:
            picture(rollout, out / f"{rollout.scene}.png")
        if gifs:
            animation(rollout, out / f"{rollout.scene}.gif")
    doc = {"format": "tpsdrive.closed_loop/1", "planner": planner.name, "planner_key": name, "mode": mode,
           "scenarios": [s.name for s in specs], "rollouts": rows, "aggregate": agg,
           "runtime_s": time.perf_counter() - t0}
    atomic_text(out / "results.json", json.dumps(doc, indent=1, default=float) + "\n")
    (out / "table.md").write_text(markdown_table(planner.name, mode, rows, agg))
    return doc


def load_results(path: str | Path) -> dict:
    doc = json.loads(Path(path).read_text())
    if doc.get("format") != "tpsdrive.closed_loop/1":
        raise ValueError(f"{path}: not a closed-loop results file (format {doc.get('format')!r})")
    return doc
