"""Named PDM rule profiles: the project's rules (docs/metrics.md) and navsim's, as its code has them.

    tpsdrive eval pdm   --scenes S --trajectories T --version v2 --rules navsim-v2
    tpsdrive eval model --checkpoint RUN ... --rules navsim-v2

The project's scorer follows docs/metrics.md. navsim's evaluator departs from it in places, and
it changed between releases (v1.1 = PDMS, v2.x = EPDMS). The navsim devkit cannot be installed
from the package registries (it needs nuplan-devkit from source), so its rules are re-implemented
as switches of ``PDMEvalConfig`` and grouped here. Each entry: the switch, the project's rule,
navsim's, and the navsim file it was read in (tags v1.1 and v2.2, i.e. after the 2025-09-29 fix
of the human filter, commit 359c7f7, navsim issue #151).

=========================  ==========================  ==========================  ==========================
switch                     project                     navsim-v1 (v1.1, PDMS)      navsim-v2 (v2.2, EPDMS)
=========================  ==========================  ==========================  ==========================
tracker.initial_steering   atan(L yaw_rate / v)        0                           0
tracker.lateral_accel      AY = v yaw_rate             AY = 0 after row 0          AY = 0 after row 0
comfort                    metrics.md windows          windows T / 8 / T, axle     windows 8 / 15, centre
scorer.multiple_lanes      front / rear pair straddle  > 1 lane holds a corner,    same as v1
                                                       none holds all four
scorer.ddc_exempt_inter.   yes                         no (DDC weight 0 in PDMS)   yes (since v2.1)
scorer.ttc_last_step       every step (clipped)        every step (observation     0 .. 31 (40 - 9)
                                                       extended by 1 s)
scorer.ddc_window_incl.    10 displacements a window   11 (steps t - 10 .. t)      11
scorer.ttc_intersection_p. box centre                  rear axle                   rear axle
scorer.ttc_skip            from NC's first contact     after the object's first    same as v1
                                                       hit that is no infraction
scorer.lk_reference        every lane centre line      (no LK in PDMS)             the route centre line
scorer.lk_intersection     resets the run              (no LK in PDMS)             skipped
ep                         masked / best (v2 clipped)  max(0, .) masked / best;    clip(max(0, .) / best);
                                                       0 if a multiplier fails     1 for all under 5 m
human_filter               with past and earlier plan  (no filter in PDMS)         alone: HC 1 (no past), EC
                                                                                   never forgiven
HC past rows               the whole past              (no HC in PDMS)             -1.5 .. -0.2 s, yaw rate 0
=========================  ==========================  ==========================  ==========================

Files (navsim, ``navsim/planning/simulation/planner/pdm_planner/``): initial steering and AY:
``simulation/batch_kinematic_bicycle.py`` and navsim's own ego states (``NavSimScenario`` /
``navsim_scenario_utils.ego_status_to_ego_state``: tire_steering_angle 0, no angular velocity); comfort: ``scoring/pdm_comfort_metrics.py``; multiple lanes, DDC, TTC
(``n_proposal_steps_to_evaluate = num_poses - max(future_time_idcs)``), LK (``self._centerline``,
``continue`` in intersections) and EP: ``scoring/pdm_scorer.py``; the human filter:
``navsim/evaluate/pdm_score.py`` (the human simulated and scored as a batch of one, without
``past_human_trajectory``; EC is added afterwards by ``scene_aggregator.py``). The LQR weights
(q_lateral (1, 10, 0)), the comfort bounds, the EC limits and the weights of the sums are the same
in every profile.

Approximated in the navsim profiles (the scene format has no room for them): navsim-v1's TTC
looks 0.9 s past the horizon on an observation navsim extends by 1 s, here clipped to the last
step; navsim's DDC / TTC observation is interpolated from 2 Hz tracks as the scene file is;
navsim-v2's two-stage (synthetic second-stage scene) aggregation is not modelled — scenes are
scored as navsim's first stage (``SceneFrameType.ORIGINAL``).
"""

from __future__ import annotations

import dataclasses

from .evaluate import PDMEvalConfig
from .scene import PDM_DT_S, PDM_STEPS
from .scorer import PDMScorerConfig
from .tracker import TrackerConfig

RULE_PROFILES = ("project", "navsim-v1", "navsim-v2")
PROFILE_VERSIONS = {"project": ("v1", "v2"), "navsim-v1": ("v1",), "navsim-v2": ("v2",)}
NAVSIM_TAG = {"navsim-v1": "v1.1", "navsim-v2": "v2.2"}

def rules_config(name: str, base: PDMEvalConfig | None = None) -> PDMEvalConfig:
    """The PDMEvalConfig of a profile (``RULE_PROFILES``); base supplies every field a profile leaves alone."""
    if name not in RULE_PROFILES:
        raise ValueError(f"--rules {name!r}, expected one of {', '.join(RULE_PROFILES)}")
    base = base or PDMEvalConfig()
    if name == "project":
        return base
    r = dataclasses.replace
    v2 = name == "navsim-v2"
    last_ttc = PDM_STEPS - round(max(base.scorer.ttc_times_s) / PDM_DT_S)  # navsim v2: 40 - 9 = 31
    scorer: PDMScorerConfig = r(base.scorer, multiple_lanes="navsim", ddc_exempt_intersection=v2,
                                ttc_last_step=last_ttc if v2 else None, lk_reference="route", lk_intersection="skip",
                                ddc_window_inclusive=True, ttc_intersection_point="rear_axle", ttc_skip="first_hit")
    tracker: TrackerConfig = r(base.tracker, initial_steering="zero", lateral_accel="navsim")
    return r(base, scorer=scorer, tracker=tracker, comfort="navsim_v2" if v2 else "navsim_v1",
             ep="navsim_v2" if v2 else "navsim_v1", human_filter="navsim")


def check_rules_version(name: str, version: str) -> None:
    """A profile scores the version(s) its navsim release defines (navsim-v1: PDMS, navsim-v2: EPDMS)."""
    if name not in RULE_PROFILES:
        raise ValueError(f"--rules {name!r}, expected one of {', '.join(RULE_PROFILES)}")
    if version not in PROFILE_VERSIONS[name]:
        raise ValueError(f"--rules {name} scores --version {' or '.join(PROFILE_VERSIONS[name])} "
                         f"(navsim {NAVSIM_TAG.get(name, '')} defines no {version}), got --version {version}")
