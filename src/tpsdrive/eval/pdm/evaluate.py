"""PDMS (NAVSIM v1) and EPDMS (NAVSIM v2) of planned trajectories over a set of scenes.

    v1: PDMS  = NC · DAC · (5·EP + 5·TTC + 2·C) / 12
    v2: EPDMS = NC · DAC · DDC · TLC · (5·EP + 5·TTC + 2·LK + 2·HC + 2·EC) / 16

Per scene: the plan (8 poses at 0.5 s, ego frame at t) is interpolated to 0.1 s and tracked by
the LQR + kinematic-bicycle simulator (``tracker``), then scored (``scorer``, ``comfort``).

EP: raw progress times the version's multiplicative sub-scores (v1: NC·DAC; v2: NC·DAC·DDC·TLC),
divided by the best such value among {agent, PDM-Closed reference}; 1 when that best is at most
``progress_threshold_m``; v2 clips to [0, 1]. The reference is the best of the PDM-Closed
proposals (``reference.pdm_closed_proposals``), scored by the same scorer with EP normalised
among the proposals, as PDM-Closed selects its own plan.

EC compares the plan with the one made 0.5 s earlier (``scene.previous_token`` looked up in the
same trajectory set), re-simulated from the ego's state then (the ``past`` row at -0.5 s) and
moved into the frame at t; EC = 1 when there is no earlier plan.

v2 human filter: the logged (human) trajectory is scored too; every sub-score on which the human
scores 0 is set to 1 for the agent (so a red light the human also ran, or a lane it also left,
is not held against the agent).

Everything that depends on the ground truth only (the reference's progress and the human's
sub-scores) is computed once per scene (``scene_reference``; ``references`` for many) and cached
on disk by ``metric_cache.py`` (one entry per scene, keyed by the scene, the rules and
``CACHE_VERSION``), so a second evaluation of the same scenes pays only for the agent.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass

import numpy as np

from ...frames import wrap_angle
from .comfort import COMFORT_RULES, comfort_ok, extended_comfort_ok, history_comfort_ok
from .reference import PDMClosedConfig, pdm_closed_proposals
from .scene import PDM_DT_S, PLAN_DT_S, PDMEgo, PDMScene, SceneFormatError
from .scorer import PDMScorerConfig, SceneGeometry, SubScores, score_proposals
from .tracker import StateIndex, TrackerConfig, interpolate_plan, track

VERSIONS = ("v1", "v2")
CACHE_VERSION = "pdm-cache/2"  # bump when a reference's values change for the same scene and config
MULTIPLICATIVE = {"v1": ("nc", "dac"), "v2": ("nc", "dac", "ddc", "tlc")}
WEIGHTED = {"v1": {"ep": 5.0, "ttc": 5.0, "c": 2.0}, "v2": {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0, "ec": 2.0}}
SCORE_NAME = {"v1": "pdms", "v2": "epdms"}
SUBSCORES = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "c", "lk", "hc", "ec")
EP_RULES = ("project", "navsim_v1", "navsim_v2")
HUMAN_FILTERS = ("project", "navsim")


@dataclass(frozen=True)
class PDMEvalConfig:
    """Everything a score depends on besides the scene and the plan. The defaults are the project's rules
    (docs/metrics.md); ``rules.rules_config`` gives navsim's. Rule fields:

    comfort: ``comfort.COMFORT_RULES`` (C / HC windows and the point accelerations are taken at).
    ep: "project" (module docstring), "navsim_v1" (navsim v1.1 / v2.0: progress clipped at 0, times
        the multipliers, over the best; 0 where the multipliers fail also when the best is within the
        threshold) or "navsim_v2" (v2.1+: the unmasked progress over the best, clipped to [0, 1]; 1 for
        every plan when the best is within the threshold).
    human_filter: "project" (the human scored with the ego's past and its own plan 0.5 s earlier,
        every sub-score it fails forgiven) or "navsim" (navsim v2's ``pdm_score``: the human scored
        alone, without past or earlier plan, so HC and EC are never forgiven, and its EP is
        normalised by its own progress).
    """

    scorer: PDMScorerConfig = PDMScorerConfig()
    pdm_closed: PDMClosedConfig = PDMClosedConfig()
    tracker: TrackerConfig = TrackerConfig()
    comfort: str = "metrics_md"
    ep: str = "project"
    human_filter: str = "project"

    def __post_init__(self) -> None:
        for name, allowed in (("comfort", COMFORT_RULES), ("ep", EP_RULES), ("human_filter", HUMAN_FILTERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"PDMEvalConfig.{name}={getattr(self, name)!r}, expected one of {allowed}")


def _check_version(version: str) -> None:
    if version not in VERSIONS:
        raise ValueError(f"PDM version {version!r}, expected one of {VERSIONS}")


# --- simulation -------------------------------------------------------------------------------
def simulate(plans: np.ndarray, ego: PDMEgo, tracker: TrackerConfig | None = None) -> np.ndarray:
    """(B, 8, 3) plans -> (B, 41, STATE_DIM) simulated states."""
    return track(interpolate_plan(np.asarray(plans, dtype=np.float64)), ego, config=tracker)


def previous_states(scene: PDMScene, plan: np.ndarray | None, tracker: TrackerConfig | None = None) -> np.ndarray | None:
    """The plan made 0.5 s earlier (its own frame), simulated from the ego state then, in the frame at t.

    (1, 41, STATE_DIM) or None when there is no such plan or the ego's past lacks the state at -0.5 s.
    """
    if plan is None or scene.previous_pose is None or len(scene.ego.past) == 0:
        return None
    past = scene.ego.past
    row = np.flatnonzero(np.abs(past[:, 0] + PLAN_DT_S) < 1e-6)
    if len(row) == 0:
        return None
    r = int(row[0])
    t_all, yaw_all = np.append(past[:, 0], 0.0), np.append(past[:, 3], 0.0)  # the pose at t is the origin
    lo, hi = max(r - 1, 0), r + 1  # central difference of the heading (one-sided at the first row)
    yaw_rate = float(wrap_angle(yaw_all[hi] - yaw_all[lo]) / (t_all[hi] - t_all[lo]))
    ego = PDMEgo(velocity=past[r, 4:6].copy(), acceleration=past[r, 6:8].copy(), yaw_rate=yaw_rate,
                 vehicle=scene.ego.vehicle)
    states = simulate(plan[None], ego, tracker)
    x0, y0, yaw0 = scene.previous_pose
    c, s = np.cos(yaw0), np.sin(yaw0)
    x, y = states[..., StateIndex.X].copy(), states[..., StateIndex.Y].copy()
    states[..., StateIndex.X] = x0 + c * x - s * y
    states[..., StateIndex.Y] = y0 + s * x + c * y
    states[..., StateIndex.YAW] = states[..., StateIndex.YAW] + yaw0
    return states


# --- combination ------------------------------------------------------------------------------
def _multiplicative(sub: dict[str, np.ndarray], version: str) -> np.ndarray:
    out = np.ones_like(sub["nc"])
    for name in MULTIPLICATIVE[version]:
        out = out * sub[name]
    return out


def masked_progress(sub: dict[str, np.ndarray], version: str, rule: str = "project") -> np.ndarray:
    """(B,) progress times the version's multiplicative sub-scores (navsim clips the progress at 0 first)."""
    progress = sub["progress"] if rule == "project" else np.maximum(sub["progress"], 0.0)
    return progress * _multiplicative(sub, version)


def normalised_progress(sub: dict[str, np.ndarray], best: float, version: str, threshold: float,
                        rule: str = "project") -> np.ndarray:
    """EP (B,) of the proposals' sub-scores ('progress' and the multiplicative ones) given the best masked
    progress (``masked_progress``) among the plans EP is normalised over; rule: ``EP_RULES`` (PDMEvalConfig)."""
    masked = masked_progress(sub, version, rule)
    if rule == "navsim_v2":
        if best <= threshold:
            return np.ones_like(masked)
        return np.clip(np.maximum(sub["progress"], 0.0) / best, 0.0, 1.0)
    if best <= threshold:
        return np.ones_like(masked) if rule == "project" else (_multiplicative(sub, version) > 0).astype(float)
    ep = masked / best
    return np.clip(ep, 0.0, 1.0) if version == "v2" and rule == "project" else ep


def combine(sub: dict[str, np.ndarray], version: str) -> np.ndarray:
    """The version's score from its sub-scores (every value (B,))."""
    weights = WEIGHTED[version]
    weighted = sum(w * sub[k] for k, w in weights.items()) / sum(weights.values())
    return _multiplicative(sub, version) * weighted


def _subscores(geom: SceneGeometry, states: np.ndarray, scene: PDMScene, prev: np.ndarray | None,
               cfg: PDMEvalConfig) -> dict[str, np.ndarray]:
    """All sub-scores but EP (raw progress under 'progress') of (B, 41, D) states."""
    s: SubScores = score_proposals(geom, states, cfg.scorer)
    out = {k: getattr(s, k) for k in ("nc", "dac", "ddc", "tlc", "ttc", "lk", "progress")}
    comfort = dict(rules=cfg.comfort, rear_axle_to_centre=scene.ego.vehicle.rear_axle_to_centre)
    out["c"] = comfort_ok(states, **comfort).astype(float)
    out["hc"] = history_comfort_ok(scene.ego.past, states, **comfort).astype(float)
    out["ec"] = np.ones(len(states)) if prev is None else extended_comfort_ok(states, np.repeat(prev, len(states), 0)).astype(float)
    return out


# --- ground-truth-only part (cached) -----------------------------------------------------------
def scene_reference(scene: PDMScene, geom: SceneGeometry, previous_human: np.ndarray | None,
                    cfg: PDMEvalConfig) -> dict:
    """{'ref_raw_progress': {v1, v2}, 'human': {v1: sub-scores, v2: sub-scores}} of one scene."""
    proposals = pdm_closed_proposals(scene, cfg.pdm_closed)  # (P, 41, 3)
    sub = _subscores(geom, track(proposals, scene.ego, config=cfg.tracker), scene, None, cfg)
    ref = {v: float(masked_progress(sub, v, cfg.ep)[_best_proposal(sub, v, cfg)]) for v in VERSIONS}
    human_states = simulate(scene.human[None], scene.ego, cfg.tracker)
    alone = cfg.human_filter == "navsim"  # navsim: the human alone, no past, no earlier plan
    prev = None if alone else previous_states(scene, previous_human, cfg.tracker)
    hsub = _subscores(geom, human_states, scene, prev, cfg)
    if alone:  # navsim's scorer gives HC 1 to a proposal scored without a past trajectory: nothing to forgive
        hsub["hc"] = np.ones_like(hsub["hc"])
    human = {}
    for v in VERSIONS:
        own = float(masked_progress(hsub, v, cfg.ep)[0])
        best = own if alone else max(own, ref[v])
        hv = dict(hsub, ep=normalised_progress(hsub, best, v, cfg.scorer.progress_threshold_m, cfg.ep))
        human[v] = {k: float(hv[k][0]) for k in SUBSCORES}
    return {"ref_raw_progress": ref, "human": human}


def _best_proposal(sub: dict[str, np.ndarray], version: str, cfg: PDMEvalConfig) -> int:
    """Index of the proposal PDM-Closed picks: the best score, EP normalised among the proposals."""
    best = float(masked_progress(sub, version, cfg.ep).max())
    scored = dict(sub, ep=normalised_progress(sub, best, version, cfg.scorer.progress_threshold_m, cfg.ep))
    return int(np.argmax(combine(scored, version)))


def pdm_closed_plan(scene: PDMScene, cfg: PDMEvalConfig = PDMEvalConfig(), version: str = "v1") -> np.ndarray:
    """PDM-Closed as a planner: its proposals tracked and scored in `scene` (the scene's agent rows are what the
    scorer checks them against), the best by the version's score, as (8, 3) poses at 0.5 .. 4 s (ego frame)."""
    _check_version(version)
    geom = SceneGeometry(scene)
    proposals = pdm_closed_proposals(scene, cfg.pdm_closed)  # (P, 41, 3)
    sub = _subscores(geom, track(proposals, scene.ego, config=cfg.tracker), scene, None, cfg)
    step = round(PLAN_DT_S / PDM_DT_S)
    return proposals[_best_proposal(sub, version, cfg), step::step][:8].copy()


# --- one scene --------------------------------------------------------------------------------
def score_plans(scene: PDMScene, plans: np.ndarray, previous_plan: np.ndarray | None, version: str,
                reference: dict, cfg: PDMEvalConfig, geom: SceneGeometry | None = None,
                states: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Sub-scores, 'progress_m' and the version's score of (B, 8, 3) plans in one scene, each (B,).

    Every plan is scored as if it were the only one (its EP is normalised by the best of itself
    and the reference), so row i equals `score_scene` of plans[i]. states: the plans' simulated
    (B, 41, STATE_DIM) states when the caller has them (`simulate(plans, scene.ego)`).
    """
    _check_version(version)
    geom = geom or SceneGeometry(scene)
    states = simulate(plans, scene.ego, cfg.tracker) if states is None else states
    sub = _subscores(geom, states, scene, previous_states(scene, previous_plan, cfg.tracker), cfg)
    masked = masked_progress(sub, version, cfg.ep)
    ref = reference["ref_raw_progress"][version]
    sub["ep"] = np.concatenate([
        normalised_progress({k: v[i:i + 1] for k, v in sub.items()}, max(float(masked[i]), ref), version,
                            cfg.scorer.progress_threshold_m, cfg.ep) for i in range(len(masked))])
    if version == "v2":  # human filter
        for k, hv in reference["human"]["v2"].items():
            if hv == 0.0:  # (navsim's human, scored alone, has HC = EC = 1: nothing of those is forgiven)
                sub[k] = np.ones_like(sub[k])
    out = {k: np.asarray(sub[k], dtype=float) for k in SUBSCORES}
    out["progress_m"] = np.asarray(sub["progress"], dtype=float)
    out[SCORE_NAME[version]] = combine(sub, version)
    return out


def score_scene(scene: PDMScene, plan: np.ndarray, previous_plan: np.ndarray | None, version: str,
                reference: dict, cfg: PDMEvalConfig, geom: SceneGeometry | None = None) -> dict:
    """{'token', sub-scores..., 'pdms' | 'epdms'} of one plan (8, 3) in one scene."""
    rows = score_plans(scene, np.asarray(plan)[None], previous_plan, version, reference, cfg, geom)
    return {"token": scene.token, **{k: float(v[0]) for k, v in rows.items()}}


# --- many scenes, many processes --------------------------------------------------------------
_WORK: dict = {}


def _reference_job(i: int) -> dict:
    scenes, by_token, cfg = _WORK["scenes"], _WORK["by_token"], _WORK["cfg"]
    scene = scenes[i]
    prev = by_token.get(scene.previous_token)
    return scene_reference(scene, SceneGeometry(scene), None if prev is None else prev.human, cfg)


def _score_job(i: int) -> dict:
    scene = _WORK["scenes"][i]
    plans, refs = _WORK["plans"], _WORK["refs"]
    return score_scene(scene, plans[scene.token], plans.get(scene.previous_token), _WORK["version"], refs[i], _WORK["cfg"])


def _map(job, n: int, workers: int) -> list:
    if workers <= 1 or n < 2:
        return [job(i) for i in range(n)]
    ctx = mp.get_context("fork")
    with ctx.Pool(min(workers, n)) as pool:
        return pool.map(job, range(n), chunksize=max(1, n // (4 * workers)))


def references(scenes: list[PDMScene], cfg: PDMEvalConfig = PDMEvalConfig(), workers: int = 1) -> list[dict]:
    """The ground-truth-only part of every scene, computed (``metric_cache.build_cache`` caches it on disk)."""
    _WORK.update(scenes=scenes, by_token={s.token: s for s in scenes}, cfg=cfg)
    return _map(_reference_job, len(scenes), workers)


def score_scenes(scenes: list[PDMScene], plans: dict[str, np.ndarray], version: str,
                 cfg: PDMEvalConfig = PDMEvalConfig(), workers: int = 1, refs: list[dict] | None = None) -> dict:
    """Mean score and sub-scores over scenes, with per-scene rows. ``plans``: token -> (8, 3)."""
    _check_version(version)
    missing = [s.token for s in scenes if s.token not in plans]
    if missing:
        raise SceneFormatError(f"{len(missing)} of {len(scenes)} scenes have no trajectory (first: {missing[0]!r}); "
                               "expected one plan per scene token")
    refs = refs if refs is not None else references(scenes, cfg, workers)
    _WORK.update(scenes=scenes, plans=plans, refs=refs, version=version, cfg=cfg)
    rows = _map(_score_job, len(scenes), workers)
    name = SCORE_NAME[version]
    keys = [k for k in SUBSCORES if version == "v2" or k in ("nc", "dac", "ep", "ttc", "c")]
    return {"version": version, "n_scenes": len(rows), name: float(np.mean([r[name] for r in rows])) if rows else float("nan"),
            "subscores": {k: float(np.mean([r[k] for r in rows])) for k in keys} if rows else {}, "per_scene": rows}
