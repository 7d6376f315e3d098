"""Scene understanding s_t (`data/scene/`): template, grammar, rule labeler, VLM labeler, review file.

The rule labeler reads what the reader returns from the synthetic world; its facts are checked
against ground truth computed here independently, from the simulator's own state (the
`world` fixture's results: the ego's route, every agent's 10 Hz history, the road layout) and
the traffic-light sidecar file — never from the vector map or the boxes the labeler reads.

The labeler reads the present only: its ego path follows the ego's current lane and the
command's successors, which is a guess of the route where the ego later turns beyond the
command's horizon. Facts that depend on the path are therefore compared on the keyframes where
that guess matched the ego's true route over the whole horizon ("route-consistent" keyframes;
the test reports how many there are). A separate test checks that no label changes when only
the future (trajectory, future boxes, future token) does.
"""

from __future__ import annotations

import bisect
import json
import os
import threading
from collections import Counter
from dataclasses import dataclass, replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import ClassVar

import numpy as np
import pytest
from shapely.geometry import Point

from tpsdrive.constants import CAMERA_CHANNELS, LIGHT_STATES_FILE
from tpsdrive.data.nuscenes import NuScenesReader
from tpsdrive.data.scene.review import (
    ReviewRecord,
    build_review_records,
    label_reader,
    load_reviewed,
    read_review_file,
    write_review_file,
)
from tpsdrive.data.scene.rules import (
    EGO_FRONT_S_M,
    LabelInputs,
    RuleConfig,
    RuleLabeler,
    SceneFacts,
    scene_description,
    stopping_distance_m,
)
from tpsdrive.data.scene.template import (
    DISTANCE_EDGES_M,
    LEAD_CLASSES,
    RIDERLESS_ATTRIBUTE,
    SceneParseError,
    SceneStruct,
    SceneTemplate,
)
from tpsdrive.data.scene.vlm_labeler import (
    HTTPChatBackend,
    HTTPEndpointConfig,
    TransformersBackend,
    VLMLabeler,
    VLMLabelerConfig,
    VLMResult,
    context_metadata,
    extract_scene_line,
)
from tpsdrive.data.world.layout import LAYOUT_CENTRE
from tpsdrive.data.world.writer import VERSION, token
from tpsdrive.frames import wrap_angle

TEMPLATE = SceneTemplate()
EXAMPLE = SceneStruct(
    area="intersection", lanes="2", crosswalk="10-20m", lighting="day", weather="rain", signal="red", lead="stopped",
    lead_distance="<10m", vru="crossing", vru_distance="10-20m", speed="5-10m/s", stopping_distance="10-20m",
    surface="wet", command="left",
)
EXAMPLE_TEXT = ("area: intersection; lanes: 2; crosswalk: 10-20m; lighting: day; weather: rain; signal: red; "
                "lead: stopped <10m; vru: crossing 10-20m; speed: 5-10m/s; braking: 10-20m wet; command: left")
CFG = RuleConfig()
EDGE_MARGIN_M = 0.25  # GT distances this close to a bin edge are not compared (path sampling, float noise)
ROUTE_MATCH_M = 0.5  # "route-consistent": every path sample within this of the ego's true route


# ------------------------------------------------------------------------------------------
# Template, parser, grammar
# ------------------------------------------------------------------------------------------
def test_example_rendering_is_canonical_and_parses_back():
    assert TEMPLATE.render(EXAMPLE) == EXAMPLE_TEXT
    assert TEMPLATE.parse(EXAMPLE_TEXT) == EXAMPLE
    assert TEMPLATE.is_complete(EXAMPLE_TEXT)


def test_render_parse_round_trip_for_every_value_of_every_field():
    n = 0
    for fld in TEMPLATE.fields:
        for value, parts in fld.parts_of().items():
            struct = replace(EXAMPLE, **parts)
            text = TEMPLATE.render(struct)
            assert f"{fld.key}: {value}" in text
            assert TEMPLATE.parse(text) == struct
            assert TEMPLATE.is_complete(text), text
            n += 1
    assert n == sum(len(TEMPLATE.field_values(k)) for k in TEMPLATE.keys)
    assert TEMPLATE.field_values("lead")[0] == "none" and "stopped 10-20m" in TEMPLATE.field_values("lead")
    assert len(TEMPLATE.field_values("braking")) == 10


def test_parse_is_lenient_about_form_only():
    fields = EXAMPLE_TEXT.split("; ")
    messy = "  ;  ".join(f.upper().replace(": ", " :   ") for f in reversed(fields)) + " ;"
    assert TEMPLATE.parse(messy) == EXAMPLE
    assert not TEMPLATE.is_prefix(messy)  # the grammar accepts only the canonical form


@pytest.mark.parametrize("text, words", [
    (EXAMPLE_TEXT.replace("signal: red", "signal: purple"), ["'signal'", "'purple'", "red, yellow, green, unknown, none"]),
    (EXAMPLE_TEXT.replace("lead: stopped <10m", "lead: stopped"), ["'lead'", "'stopped'", "stopped <10m"]),
    (EXAMPLE_TEXT.replace("braking: 10-20m wet", "braking: 15m wet"), ["'braking'", "'15m wet'", "10-20m wet"]),
    (EXAMPLE_TEXT.replace("; command: left", ""), ["'command'", "missing"]),
    (EXAMPLE_TEXT + "; command: left", ["'command'", "twice"]),
    (EXAMPLE_TEXT + "; mood: happy", ["'mood'", "fields: area"]),
    (EXAMPLE_TEXT.replace("lanes: 2", "lanes 2"), ["'lanes 2'", "key: value"]),
])
def test_parse_errors_are_one_line_and_name_the_field(text, words):
    with pytest.raises(SceneParseError) as err:
        TEMPLATE.parse(text)
    msg = str(err.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg
    assert TEMPLATE.errors(text)[0] == msg
    assert TEMPLATE.errors(EXAMPLE_TEXT) == []


def test_struct_rejects_illegal_values():
    with pytest.raises(SceneParseError, match=r"SceneStruct.signal='purple'.*legal: red"):
        replace(EXAMPLE, signal="purple")
    with pytest.raises(SceneParseError, match="lead_distance"):
        replace(EXAMPLE, lead="none")  # a distance without a lead
    with pytest.raises(SceneParseError, match="vru_distance"):
        replace(EXAMPLE, vru_distance=None)


def test_allowed_next_lists_the_legal_completions_of_the_current_field():
    first = TEMPLATE.allowed_next("")
    assert first == tuple(sorted(f"area: {v}; " for v in TEMPLATE.field_values("area")))
    assert TEMPLATE.allowed_next("area: intersection; lanes: ") == ("1; ", "2; ", "3; ", "4+; ", "unknown; ")
    assert TEMPLATE.allowed_next("area: intersection; lan") == tuple(
        sorted(f"es: {v}; " for v in TEMPLATE.field_values("lanes")))
    lead_prefix = EXAMPLE_TEXT.split("lead: ")[0] + "lead: sto"
    assert TEMPLATE.allowed_next(lead_prefix) == tuple(sorted(f"pped {d}; " for d in ("<10m", "10-20m", "20-30m", "30-50m")))
    last = EXAMPLE_TEXT.rsplit("command: ", 1)[0] + "command: "
    assert TEMPLATE.allowed_next(last) == ("left", "right", "straight")
    assert TEMPLATE.allowed_next(EXAMPLE_TEXT) == ()
    with pytest.raises(SceneParseError, match=r"field 'signal'.*'red; '"):
        TEMPLATE.allowed_next(EXAMPLE_TEXT.split("signal: ")[0] + "signal: blue")


def _toy_vocabulary() -> list[str]:
    """Single characters of the template, whole words, words with their separators, and junk."""
    chars = sorted({c for k in TEMPLATE.keys for v in TEMPLATE.field_values(k) for c in f"{k}: {v}; "})
    words = list(TEMPLATE.vocabulary())
    return ["", "xyz", "<scene>", *chars, *words, *[f" {w}" for w in words], *[f"{k}:" for k in TEMPLATE.keys],
            ": ", "; ", ";", "intersection; lanes", "m; lead", " <10m; vru", "left; area"]


def test_token_transitions_match_the_character_dfa():
    grammar = TEMPLATE.grammar
    vocab = _toy_vocabulary()
    table = grammar.token_transitions(vocab)
    assert len(table) == grammar.num_states
    for state in range(grammar.num_states):
        expected = {i: grammar.step(state, t) for i, t in enumerate(vocab) if t and grammar.step(state, t) is not None}
        assert table[state] == expected
    assert 0 not in table[0] and 1 not in table[0]  # '' and 'xyz' are never legal


def test_constrained_random_walks_always_parse():
    grammar = TEMPLATE.grammar
    vocab = _toy_vocabulary()
    table = grammar.token_transitions(vocab)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(200):
        state, text = 0, ""
        while not grammar.is_accepting(state):  # a decoder would also allow '</scene>' once accepting
            ids = sorted(table[state])
            tid = ids[int(rng.integers(len(ids)))]
            state, text = table[state][tid], text + vocab[tid]
        struct = TEMPLATE.parse(text)
        assert TEMPLATE.render(struct) == text
        seen.add(text)
    assert len(seen) > 150


def test_prompt_spec_lists_every_legal_value():
    spec = TEMPLATE.prompt_spec().splitlines()
    assert [line.split(":")[0] for line in spec] == list(TEMPLATE.keys)
    for key, line in zip(TEMPLATE.keys, spec):
        assert line.split(": ", 1)[1].split(" | ") == list(TEMPLATE.field_values(key))


def test_stopping_distance_formula():
    # d = v t_r + v^2 / (2 mu g): 10 m/s, 1 s, dry 0.7 -> 10 + 100 / 13.734 = 17.28 m; wet 0.4 -> 22.74 m
    assert stopping_distance_m(10.0, 0.7, 1.0) == pytest.approx(10.0 + 100.0 / (2 * 0.7 * 9.81))
    assert stopping_distance_m(10.0, 0.4, 1.0) == pytest.approx(22.742, abs=1e-3)
    assert stopping_distance_m(0.0, 0.4, 1.0) == 0.0


# ------------------------------------------------------------------------------------------
# Rule labeler on the synthetic world
# ------------------------------------------------------------------------------------------
@dataclass
class Labeled:
    """One keyframe's rule label with what the checks need (images dropped)."""

    token: str
    scene: str
    keyframe: int
    timestamp_us: int
    struct: SceneStruct
    facts: SceneFacts
    speed: float
    trajectory_end_speed: float  # m/s between the last two GT waypoints
    route_consistent: bool


@pytest.fixture(scope="module")
def labeled(world) -> list[Labeled]:
    """Every keyframe of the world, labelled; route_consistent: P lies within ROUTE_MATCH_M of the true route."""
    reader = NuScenesReader(world.dataroot, VERSION)
    rule = RuleLabeler(CFG)
    keyframes = {token(res.scenario.name, "sample", k): (res, k) for res in world.results for k in range(len(res.captures))}
    out = []
    for i in range(len(reader)):
        sample, targets = reader[i]
        inputs = LabelInputs.at(sample, targets, scene_description(reader, sample))
        facts = rule.measure(inputs)
        struct = rule.to_struct(facts, inputs)
        res, k = keyframes[sample.token]
        cap = res.captures[k]
        route = res.scenario.agents[0].route
        s0 = res.scenario.history.front_s[cap.step, 0] - EGO_FRONT_S_M
        seg = (route.s >= s0 - 1.0) & (route.s <= s0 + CFG.path_length_m + 10.0)
        route_xy = cap.ego_pose.inverse().apply(np.column_stack([route.xy[seg], np.zeros(seg.sum())]))[:, :2]
        horizon = facts.path.s <= EGO_FRONT_S_M + CFG.lookahead_m + 5.0
        gap = np.sqrt(((facts.path.xy[horizon, None] - route_xy[None]) ** 2).sum(-1).min(axis=1)).max()
        traj = targets.trajectory
        end_speed = float(np.hypot(*(traj.poses[-1, :2] - traj.poses[-2, :2])) / traj.dt) if traj.all_valid else np.nan
        out.append(Labeled(sample.token, res.scenario.name, k, sample.timestamp_us, struct, facts,
                           sample.kinematics.speed, end_speed, bool(gap <= ROUTE_MATCH_M)))
    assert len(out) == len(keyframes)
    return out


def _sim(world, lab: Labeled):
    res = next(r for r in world.results if r.scenario.name == lab.scene)
    sc = res.scenario
    return sc, sc.history, sc.agents[0].route, res.captures[lab.keyframe].step


def _route_frame(route, points: np.ndarray, s_lo: float, s_hi: float):
    """Points (K, 2) global -> (s, d, heading) on the simulator's ego route, searched over [s_lo, s_hi]."""
    idx = np.flatnonzero((route.s >= s_lo) & (route.s <= s_hi))
    near = idx[np.argmin(((points[:, None, :] - route.xy[idx][None]) ** 2).sum(-1), axis=1)]
    h = route.yaw[near]
    off = points - route.xy[near]
    return (route.s[near] + off[:, 0] * np.cos(h) + off[:, 1] * np.sin(h),
            -off[:, 0] * np.sin(h) + off[:, 1] * np.cos(h), h)


def _bin(gap: float) -> str:
    return ("<10m", "10-20m", "20-30m", "30-50m")[int(np.searchsorted(DISTANCE_EDGES_M, gap, side="right"))]


def _near_edge(gap: float) -> bool:
    return bool(np.min(np.abs(np.asarray(DISTANCE_EDGES_M) - gap)) < EDGE_MARGIN_M)


def test_rule_labels_are_valid_and_every_field_varies(labeled, capsys):
    assert len(labeled) == 800
    histograms = {key: Counter() for key in TEMPLATE.keys}
    for lab in labeled:
        text = TEMPLATE.render(lab.struct)
        assert TEMPLATE.parse(text) == lab.struct and TEMPLATE.is_complete(text)
        for fld in TEMPLATE.fields:
            histograms[fld.key][fld.render(lab.struct).split(" ")[0] if fld.key in ("lead", "vru") else fld.render(lab.struct)] += 1
    with capsys.disabled():
        print("\nrule-label histograms on the test world (800 keyframes):")
        for key, hist in histograms.items():
            print(f"  {key:9s} " + ", ".join(f"{v}: {n}" for v, n in hist.most_common()))
        print(f"  route-consistent keyframes: {sum(lab.route_consistent for lab in labeled)}")
    for key, hist in histograms.items():
        assert len(hist) >= 2, f"{key} takes one value only: {dict(hist)}"


def test_signal_is_the_sidecar_state_of_the_light_governing_the_ego(world, labeled):
    with open(os.path.join(world.dataroot, VERSION, LIGHT_STATES_FILE)) as f:
        sidecar = json.load(f)["scenes"]
    compared = Counter()
    for lab in labeled:
        sc, h, route, step = _sim(world, lab)
        front = h.front_s[step, 0]
        expected, ambiguous = "none", False
        for stop in route.stops:  # the simulator's record of which light governs the ego where
            light = next(lt for lt in sc.road.lights if lt.token == stop.light)
            s, _, _ = _route_frame(route, np.array([light.position[:2]]), stop.s - 5.0, stop.s + 5.0)
            g = float(s[0]) - front
            lo, hi = -CFG.signal_behind_tolerance_m, CFG.lookahead_m
            if abs(g - lo) < 0.5 or abs(g - hi) < 0.5:
                ambiguous = True
            elif lo <= g <= hi:
                changes = sidecar[lab.scene][stop.light]
                expected = changes[bisect.bisect_right([t for t, _ in changes], lab.timestamp_us) - 1][1]
        if ambiguous:
            continue
        assert lab.struct.signal == expected, (lab.scene, lab.keyframe, lab.struct.signal, expected)
        compared[expected] += 1
    assert compared["red"] > 20 and compared["green"] > 20 and compared["none"] > 100, compared


def test_crosswalk_distance_follows_the_route(world, labeled):
    compared = 0
    for lab in labeled:
        _, h, route, step = _sim(world, lab)
        front = h.front_s[step, 0]
        gaps = [max(0.0, s_in - front) for s_in, s_out in route.crosswalks.values()
                if s_out >= front and s_in - front <= CFG.lookahead_m]
        if any(_near_edge(g) or abs(g - CFG.lookahead_m) < EDGE_MARGIN_M for g in gaps):
            continue
        if not lab.route_consistent:
            continue
        assert lab.struct.crosswalk == (_bin(min(gaps)) if gaps else "none"), (lab.scene, lab.keyframe, gaps)
        compared += 1
    assert compared > 450  # of 545 route-consistent keyframes (P from the present: the lanes by the command)


def test_lead_vehicle_agrees_with_the_simulator(world, labeled):
    compared = 0
    for lab in (lab for lab in labeled if lab.route_consistent):
        sc, h, route, step = _sim(world, lab)
        front = h.front_s[step, 0]
        ids = [a for a in range(1, h.x.shape[1]) if h.present[step, a] and sc.agents[a].cls in LEAD_CLASSES]
        expected = None
        if ids:
            pts = np.column_stack([h.x[step, ids], h.y[step, ids]])
            s, d, heading = _route_frame(route, pts, front - 10.0, front + CFG.path_length_m + 10.0)
            gap = s - front - np.array([sc.agents[a].size[0] for a in ids]) / 2
            ok = ((np.abs(d) <= CFG.lead_half_width_m) & (s > front) & (gap <= CFG.lookahead_m)
                  & (np.abs(wrap_angle(h.yaw[step, ids] - heading)) <= np.radians(CFG.lead_max_heading_deg)))
            if ok.any():
                expected = max(0.0, float(gap[ok].min()))
        if expected is None:
            assert lab.facts.lead_index is None and lab.struct.lead == "none", (lab.scene, lab.keyframe)
        else:
            assert lab.facts.lead_m == pytest.approx(expected, abs=0.3), (lab.scene, lab.keyframe)
            if not _near_edge(expected):
                assert lab.struct.lead_distance == _bin(expected)
        compared += 1
    assert compared > 400


def test_stopping_behind_a_stopped_vehicle_labels_the_lead_stopped(world, labeled):
    """Keyframes whose GT future ends at a standstill behind a vehicle that is already stopped now."""
    cases = []
    for lab in labeled:
        if not lab.speed > CFG.stopped_speed_mps or not lab.trajectory_end_speed < 0.5:
            continue
        sc, h, route, step = _sim(world, lab)
        end = step + 40  # 4 s later (10 Hz), the last GT waypoint
        if end >= h.x.shape[0]:
            continue
        ids = [a for a in range(1, h.x.shape[1]) if h.present[end, a] and sc.agents[a].cls in LEAD_CLASSES]
        if not ids:
            continue
        front_end = h.front_s[end, 0]
        pts = np.column_stack([h.x[end, ids], h.y[end, ids]])
        s, d, _ = _route_frame(route, pts, front_end - 5.0, front_end + 20.0)
        gap = s - front_end - np.array([sc.agents[a].size[0] for a in ids]) / 2
        blocking = [a for a, g, dd in zip(ids, gap, d) if 0.0 < g <= 8.0 and abs(dd) <= CFG.lead_half_width_m]
        if blocking and all(h.speed[end, a] < 0.2 and h.speed[step, a] < CFG.stopped_speed_mps - 0.1 for a in blocking):
            cases.append(lab)
    assert cases, "the test world holds no keyframe that stops behind a stopped vehicle"
    for lab in cases:
        assert lab.struct.lead == "stopped", (lab.scene, lab.keyframe, lab.struct)


def test_vulnerable_road_users_agree_with_the_simulator(world, labeled):
    agree = compared = 0
    for lab in (lab for lab in labeled if lab.route_consistent):
        sc, h, route, step = _sim(world, lab)
        front = h.front_s[step, 0]
        kept = [cw for cw in sc.road.crosswalks if cw.token in route.crosswalks
                and route.crosswalks[cw.token][1] >= front and route.crosswalks[cw.token][0] - front <= CFG.lookahead_m]
        ids = [a for a in range(1, h.x.shape[1]) if h.present[step, a] and sc.agents[a].cls in ("pedestrian", "bicycle")
               and h.attribute[step, a] != RIDERLESS_ATTRIBUTE]
        status = "none"
        if ids:
            pts = np.column_stack([h.x[step, ids], h.y[step, ids]])
            s, d, heading = _route_frame(route, pts, front - 10.0, front + CFG.path_length_m + 10.0)
            g = s - front
            across = np.abs(h.speed[step, ids] * np.sin(h.yaw[step, ids] - heading))
            near = (np.abs(d) <= CFG.vru_half_width_m) & (g >= 0) & (g <= CFG.lookahead_m)
            on_crosswalk = [sc.agents[a].cls == "pedestrian" and any(cw.polygon.contains(Point(p)) for cw in kept)
                            for a, p in zip(ids, pts)]
            if any(on_crosswalk) or (near & (across >= CFG.vru_crossing_speed_mps)).any():
                status = "crossing"
            elif near.any():
                status = "present"
        agree += lab.struct.vru == status
        compared += 1
    assert compared > 400 and agree >= compared - 2, f"{agree} of {compared} agree"


def test_area_lanes_and_curvature_follow_the_layout(world, labeled):
    kinds = {"4way": "intersection", "T": "t-junction"}
    counts = Counter()
    for lab in labeled:
        sc, h, route, step = _sim(world, lab)
        front = h.front_s[step, 0]
        s0 = front - EGO_FRONT_S_M
        area = lab.struct.area
        # Junction: signed distance along the route to the point nearest the intersection centre.
        if sc.road.kind in kinds:
            s_c, _, _ = _route_frame(route, np.array([LAYOUT_CENTRE]), 0.0, route.length)
            delta = float(s_c[0]) - s0
            if -5.0 <= delta <= 20.0:
                assert area == kinds[sc.road.kind], (lab.scene, lab.keyframe, delta, area)
                counts["junction"] += 1
            elif delta < -25.0 or delta > 40.0:
                assert area in ("straight road", "curved road"), (lab.scene, lab.keyframe, delta, area)
                counts["road"] += 1
        else:
            assert area in ("straight road", "curved road")
        # Curvature off junctions: heading change of the route over the curve look-ahead.
        if area in ("straight road", "curved road") and lab.route_consistent:
            ahead = (route.s >= s0) & (route.s <= s0 + CFG.curve_lookahead_m)
            change = np.degrees(np.abs(wrap_angle(route.yaw[ahead] - route.yaw[ahead][0])).max())
            if abs(change - CFG.curve_min_heading_change_deg) > 2.0:
                assert area == ("curved road" if change > CFG.curve_min_heading_change_deg else "straight road"), (
                    lab.scene, lab.keyframe, change)
                counts[area] += 1
        # Lanes per direction while the ego is on a road lane (not an intersection connector).
        ends = np.cumsum([0.0] + [sc.road.lanes[t].path.length for t in route.lanes])
        li = int(np.searchsorted(ends, s0, side="right")) - 1
        if not sc.road.lanes[route.lanes[li]].is_connector and ends[li] + 2.0 <= s0 <= ends[li + 1] - 2.0:
            assert lab.struct.lanes == str(sc.road.n_lanes), (lab.scene, lab.keyframe)
            counts["lanes"] += 1
    assert counts["junction"] > 200 and counts["road"] > 150 and counts["curved road"] > 30 and counts["lanes"] > 600, counts


def test_speed_braking_and_conditions(world, labeled):
    sims = {res.scenario.name: res.scenario for res in world.results}
    for lab in labeled:
        sc = sims[lab.scene]
        assert (lab.struct.lighting, lab.struct.weather) == (sc.lighting, sc.weather)
        assert lab.struct.surface == ("wet" if sc.weather == "rain" else "dry")
        mu = CFG.friction_wet if sc.weather == "rain" else CFG.friction_dry
        d = lab.speed * CFG.reaction_time_s + lab.speed ** 2 / (2 * mu * 9.81)
        assert lab.facts.stopping_distance_m == pytest.approx(d)
        edges = (5.0, 10.0, 20.0, 30.0)
        assert lab.struct.stopping_distance == ("<5m", "5-10m", "10-20m", "20-30m", ">30m")[int(np.searchsorted(edges, d, side="right"))]
        speed_edges = (0.5, 5.0, 10.0, 15.0)
        assert lab.struct.speed == ("stopped", "0.5-5m/s", "5-10m/s", "10-15m/s", ">15m/s")[
            int(np.searchsorted(speed_edges, lab.speed, side="right"))]


# ------------------------------------------------------------------------------------------
# VLM labeler (HTTP stub, fake transformers model) and the review file
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def samples(world):
    reader = NuScenesReader(world.dataroot, VERSION)
    rule = RuleLabeler(CFG)
    out = []
    for i in (0, 57, 123, 300):
        sample, targets = reader[i]
        description = scene_description(reader, sample)
        out.append((sample, rule.label(LabelInputs.at(sample, targets, description)), description))
    return out


class _ChatStub(BaseHTTPRequestHandler):
    """An OpenAI-compatible chat-completions stub; the path prefix picks the behaviour."""

    answer = ""  # set per test: the text /good answers
    requests: ClassVar[list] = []

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).requests.append((self.path, dict(self.headers), body))
        if self.path.startswith("/fail"):
            self._send(500, b'{"error": "model crashed"}')
        elif self.path.startswith("/notjson"):
            self._send(200, b"<html>gateway</html>")
        elif self.path.startswith("/nochoices"):
            self._send(200, b'{"id": "x"}')
        else:
            text = type(self).answer if self.path.startswith("/good") else "The scene is sunny and busy."
            self._send(200, json.dumps({"choices": [{"message": {"role": "assistant", "content": text}}]}).encode())

    def _send(self, code: int, payload: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    def log_message(self, *args):  # keep pytest output clean
        pass


@pytest.fixture
def chat_server():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _ChatStub)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    _ChatStub.requests = []
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()
    thread.join(5)


def _http_labeler(url: str, **kw) -> VLMLabeler:
    cfg = HTTPEndpointConfig(url=url, model="stub-vlm", api_key_env="TPS_SCENE_TEST_KEY", timeout_s=5.0, retries=0, **kw)
    return VLMLabeler(HTTPChatBackend(cfg), TEMPLATE, VLMLabelerConfig(cameras=("CAM_FRONT", "CAM_BACK"), image_max_side=64))


def test_http_labeler_good_endpoint(chat_server, samples, monkeypatch):
    monkeypatch.setenv("TPS_SCENE_TEST_KEY", "secret-key")
    sample, rule, description = samples[0]
    _ChatStub.answer = f"Here is the annotation:\n```\n{TEMPLATE.render(rule).upper()}\n```"
    res = _http_labeler(f"{chat_server}/good/v1/chat/completions").label(sample, context_metadata(sample, description))
    assert res.status == "ok" and res.struct == rule and res.sample_token == sample.token and res.error == ""
    path, headers, body = _ChatStub.requests[-1]
    assert path == "/good/v1/chat/completions" and headers["Authorization"] == "Bearer secret-key"
    assert body["model"] == "stub-vlm" and body["temperature"] == 0.0
    content = body["messages"][0]["content"]
    images = [c for c in content if c["type"] == "image_url"]
    assert len(images) == 2 and all(c["image_url"]["url"].startswith("data:image/jpeg;base64,") for c in images)
    prompt = content[-1]["text"]
    assert "CAM_FRONT, CAM_BACK" in prompt and TEMPLATE.prompt_spec() in prompt
    assert f"navigation command: {sample.command_name}" in prompt and description in prompt


@pytest.mark.parametrize("route, status, words", [
    ("/bad/v1/chat/completions", "parse_error", ["The scene is sunny"]),
    ("/fail/v1/chat/completions", "backend_error", ["HTTP 500", "model crashed"]),
    ("/notjson/v1/chat/completions", "backend_error", ["non-JSON", "gateway"]),
    ("/nochoices/v1/chat/completions", "backend_error", ["choices[0].message.content"]),
])
def test_http_labeler_reports_failures_per_sample(chat_server, samples, route, status, words, monkeypatch):
    monkeypatch.delenv("TPS_SCENE_TEST_KEY", raising=False)
    sample = samples[1][0]
    res = _http_labeler(chat_server + route).label(sample)
    assert res.status == status and res.struct is None and res.sample_token == sample.token
    assert "\n" not in res.error
    for w in words:
        assert w in res.error or w in res.text, (res.error, res.text)
    assert "Authorization" not in _ChatStub.requests[-1][1]


def test_http_labeler_unreachable_endpoint(samples):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = _http_labeler(f"http://127.0.0.1:{port}/v1/chat/completions").label(samples[0][0])
    assert res.status == "backend_error" and "request to" in res.error


def test_malformed_answers_name_the_bad_field(samples):
    sample, rule, _ = samples[2]
    bad = TEMPLATE.render(rule).replace(f"lighting: {rule.lighting}", "lighting: dusk")
    res = VLMLabeler(lambda images, prompt: bad, TEMPLATE).label(sample)
    assert res.status == "parse_error" and "'lighting'" in res.error and "'dusk'" in res.error and "day, night" in res.error
    res = VLMLabeler(lambda images, prompt: 42, TEMPLATE).label(sample)
    assert res.status == "backend_error" and "int" in res.error
    per_line = "\n".join(f"{f.key}: {f.render(rule)}" for f in TEMPLATE.fields)
    assert extract_scene_line(f"Sure.\n{per_line}\nDone.", TEMPLATE) == TEMPLATE.render(rule)


def test_transformers_backend_plumbing(samples):
    """A fake model / processor with the transformers API: messages in, only the new tokens decoded."""
    sample, rule, _ = samples[0]

    class Processor:
        def apply_chat_template(self, messages, **kw):
            self.messages, self.kw = messages, kw
            return {"input_ids": np.array([[11, 12, 13]])}

        def batch_decode(self, ids, skip_special_tokens):
            self.decoded = ids
            return [TEMPLATE.render(rule)]

    class Model:
        def generate(self, input_ids, max_new_tokens, do_sample):
            self.max_new_tokens, self.do_sample = max_new_tokens, do_sample
            return np.concatenate([input_ids, [[7, 8, 9]]], axis=1)

    proc, model = Processor(), Model()
    labeler = VLMLabeler(TransformersBackend(model, proc, max_new_tokens=33), TEMPLATE, VLMLabelerConfig())
    res = labeler.label(sample)
    assert res.status == "ok" and res.struct == rule
    content = proc.messages[0]["content"]
    assert [c["type"] for c in content] == ["image"] * len(CAMERA_CHANNELS) + ["text"]
    assert proc.kw["add_generation_prompt"] and proc.kw["return_dict"]
    assert proc.decoded.tolist() == [[7, 8, 9]] and model.max_new_tokens == 33 and model.do_sample is False


def test_review_file_round_trip(samples, tmp_path):
    rules = {s.token: r for s, r, _ in samples}
    t = [s.token for s, _, _ in samples]
    changed = replace(rules[t[1]], signal="green" if rules[t[1]].signal != "green" else "red")
    answers = {t[0]: TEMPLATE.render(rules[t[0]]), t[1]: TEMPLATE.render(changed), t[2]: "area: volcano"}

    def backend(images, prompt):
        for tok, text in answers.items():  # the stub knows which sample it sees by the metadata line
            if tok in prompt:
                return text
        raise ConnectionError("stub endpoint down")

    vlm = VLMLabeler(backend, TEMPLATE)
    results = [vlm.label(s, {"sample": s.token}) for s, _, _ in samples]
    assert [r.status for r in results] == ["ok", "ok", "parse_error", "backend_error"]
    records = build_review_records(rules, results, TEMPLATE)
    assert records[0].disagreements == {}
    assert records[1].disagreements == {"signal": [rules[t[1]].signal, changed.signal]}
    assert records[2].vlm_label == "area: volcano" and "'area'" in records[2].error
    assert "ConnectionError: stub endpoint down" in records[3].error

    path = str(tmp_path / "review.jsonl")
    write_review_file(path, records, TEMPLATE)
    assert read_review_file(path) == records
    with open(path) as f:
        header = json.loads(f.readline())
    assert header["format"] == "tpsdrive.scene_review/1" and header["fields"] == list(TEMPLATE.keys)

    assert load_reviewed(path, TEMPLATE) == {}  # nothing reviewed yet
    assert load_reviewed(path, TEMPLATE, accept_agreements=True) == {t[0]: rules[t[0]]}
    edited = replace(rules[t[2]], vru="none", vru_distance=None)
    records[1] = replace(records[1], decision="vlm")
    records[2] = replace(records[2], decision="edited", final_label=TEMPLATE.render(edited), note="pedestrian was on the kerb")
    records[3] = replace(records[3], decision="rule")
    write_review_file(path, records, TEMPLATE)
    assert load_reviewed(path, TEMPLATE) == {t[1]: changed, t[2]: edited, t[3]: rules[t[3]]}

    records[2] = replace(records[2], final_label="area: volcano")
    write_review_file(path, records, TEMPLATE)
    with pytest.raises(SceneParseError, match=rf"review.jsonl:4: sample {t[2]}, decision 'edited': scene field 'area'"):
        load_reviewed(path, TEMPLATE)
    with open(path, "a") as f:
        f.write("\n{not json\n")
    with pytest.raises(SceneParseError, match=r"review.jsonl:7: not valid JSON"):
        read_review_file(path)


def test_review_record_fields_are_checked(tmp_path):
    path = tmp_path / "r.jsonl"
    rec = ReviewRecord("tok", EXAMPLE_TEXT, EXAMPLE_TEXT, "ok")
    write_review_file(str(path), [rec])
    lines = path.read_text().splitlines()
    path.write_text(lines[0] + "\n" + lines[1].replace('"decision": ""', '"decision": "maybe"') + "\n")
    with pytest.raises(SceneParseError, match=r"r.jsonl:2: decision 'maybe'"):
        read_review_file(str(path))
    path.write_text('{"format": "other"}\n')
    with pytest.raises(SceneParseError, match="expected a header"):
        read_review_file(str(path))
    assert isinstance(VLMResult("t", "", None, "backend_error", "x"), VLMResult)


def test_label_reader_runs_both_labelers(world):
    reader = NuScenesReader(world.dataroot, VERSION)
    rule = RuleLabeler(CFG)
    calls = []

    def backend(images, prompt):
        calls.append((len(images), prompt))
        return "I cannot tell."

    rules, results = label_reader(reader, indices=[0, 41], rule=rule, vlm=VLMLabeler(backend, TEMPLATE))
    assert list(rules) == [reader.sample_tokens[0], reader.sample_tokens[41]]
    assert [r.sample_token for r in results] == list(rules) and all(r.status == "parse_error" for r in results)
    assert all(n == len(CAMERA_CHANNELS) and "scene description: " in p for n, p in calls)


def test_rules_on_the_real_nuscenes_layout(tmp_path):
    """The same rules on a hand-built dataset in the real layout (CAN bus, map expansion, no light states).

    Expectations from the fixture's path-frame geometry: the ego drives +x at 5 m/s, turns left
    at x = 17.5 m on a 10 m radius; the crosswalk spans x in [24, 27], so the path enters it at
    arc length 17.5 + 10 asin(6.5 / 10) from the origin; the light at x = 18 faces the ego; the
    pedestrian walks across the crosswalk; the car drives in the left lane; the drivable area is an
    L-shaped corner (two arms: no junction).
    """
    import math

    from fixtures import real_layout as W  # tests/ is on sys.path (conftest.py)

    rule = RuleLabeler(CFG)
    reader = NuScenesReader(W.build_real_layout(str(tmp_path / "real")), W.VERSION)
    sample, targets = reader[0]
    inputs = LabelInputs.at(sample, targets, scene_description(reader, sample))
    facts = rule.measure(inputs)
    s_in = W.STRAIGHT_END_M + W.TURN_RADIUS_M * math.asin((24.0 - W.STRAIGHT_END_M) / W.TURN_RADIUS_M)
    assert facts.crosswalk_m == pytest.approx(s_in - EGO_FRONT_S_M, abs=0.05)
    assert facts.junction_arms == 2 and sample.kinematics.source == "can_bus"
    assert TEMPLATE.render(rule.to_struct(facts, inputs)) == (
        "area: curved road; lanes: 2; crosswalk: 20-30m; lighting: day; weather: clear; signal: unknown; "
        "lead: none; vru: crossing 20-30m; speed: 5-10m/s; braking: 5-10m dry; command: straight")
    sample, targets = reader[7]  # the front bumper (x = 17.5 + 2.54) is past the light at x = 18
    assert rule.label(LabelInputs.at(sample, targets)).signal == "none"
    parking = NuScenesReader(W.build_real_layout(str(tmp_path / "lot"), description="Parking lot, peds"), W.VERSION)
    sample, targets = parking[0]
    assert rule.label(LabelInputs.at(sample, targets, scene_description(parking, sample))).area == "parking area"


# ------------------------------------------------------------------------------------------
# Present only: the future never changes a label; P follows the current lane
# ------------------------------------------------------------------------------------------
def _wild_futures(traj) -> dict[str, object]:
    """Future trajectories unlike the driven one (same length and dt): a U-turn, a stop, a lane offset, a swerve."""
    n = len(traj.poses)
    t = np.arange(1, n + 1) * traj.dt
    th = np.pi * t / t[-1]  # a half circle of radius 6 m: back the way it came
    u_turn = np.column_stack([6.0 * np.sin(th), 6.0 * (1.0 - np.cos(th)), th])
    stop = np.zeros((n, 3))
    offset = traj.poses + np.array([0.0, 3.5, 0.0])
    swerve = np.column_stack([8.0 * t, -4.0 * np.sin(th), np.full(n, -0.6)])
    valid = np.ones(n, dtype=bool)
    return {name: replace(traj, poses=poses, valid=valid) for name, poses in
            (("u-turn", u_turn), ("stop", stop), ("offset", offset), ("swerve", swerve))}


def test_labels_do_not_change_when_only_the_future_does(world):
    """Same present, same command, any future: the rendered s_t is identical.

    The same futures do move labels measured along them (``path_through`` the future poses, as
    the labeler did before it read the present only), so the check has teeth.
    """
    from tpsdrive.types import Boxes

    reader = NuScenesReader(world.dataroot, VERSION)
    rule = RuleLabeler(CFG)
    changed_if_read = compared = 0
    for i in range(0, len(reader), 9):
        sample, targets = reader[i]
        description = scene_description(reader, sample)
        inputs = LabelInputs.at(sample, targets, description)
        text = rule.label_text(inputs)
        for name, traj in _wild_futures(targets.trajectory).items():
            other = replace(targets, trajectory=traj, future_boxes=Boxes.empty(), future_token="elsewhere",
                            future_ego_pose=None)
            assert rule.label_text(LabelInputs.at(sample, other, description)) == text, (sample.token, name)
            along = rule.path_through(np.vstack([np.zeros((1, 3)), traj.poses]), targets.vector_map, inputs.command)
            changed_if_read += TEMPLATE.render(rule.to_struct(rule.measure_along(inputs, along), inputs)) != text
            compared += 1
    assert compared >= 300 and changed_if_read > compared // 4, (changed_if_read, compared)


def test_the_labeler_takes_present_inputs_only(world):
    reader = NuScenesReader(world.dataroot, VERSION)
    sample, targets = reader[0]
    rule = RuleLabeler(CFG)
    with pytest.raises(TypeError, match="RuleLabeler takes LabelInputs"):
        rule.measure(targets)
    with pytest.raises(TypeError):
        rule.label(sample, targets)  # the old signature: no way to hand it the future
    with pytest.raises(ValueError, match=r"LabelInputs.command='uturn'; expected one of straight, left, right"):
        replace(LabelInputs.at(sample, targets), command="uturn")
    with pytest.raises(ValueError, match=r"poses must be a finite \(K >= 1, 3\) array, got shape \(0, 3\)"):
        rule.path_through(np.zeros((0, 3)), targets.vector_map, "straight")


def _lane(token: str, xy: np.ndarray):
    from tpsdrive.types import MapElement

    heading = np.arctan2(*np.gradient(xy, axis=0).T[::-1])
    return MapElement(token, np.column_stack([xy, heading]))


def _arc(x0: float, y0: float, radius: float, left: bool, n: int = 40) -> np.ndarray:
    th = np.linspace(0.0, np.pi / 2, n)
    sign = 1.0 if left else -1.0
    return np.column_stack([x0 + radius * np.sin(th), y0 + sign * radius * (1.0 - np.cos(th))])


def _inputs(lanes, command: str, speed: float = 5.0) -> LabelInputs:
    from tpsdrive.types import Boxes, EgoKinematics, VectorMap

    kin = EgoKinematics(np.array([speed, 0.0]), np.zeros(2), 0.0, "can_bus")
    return LabelInputs(Boxes.empty(), VectorMap(lanes=lanes), kin, {"lighting": "day", "weather": "clear"}, command)


def test_ego_path_follows_the_current_lane_and_the_command():
    """Hand-built lanes, ego frame: connectors sharing a start at the ego pick by command; offsets fade; no lane: straight."""
    rule = RuleLabeler(CFG)
    x = np.linspace(-2.0, 0.0, 5)
    approach = _lane("approach", np.column_stack([np.linspace(-20.0, -2.0, 37), np.zeros(37)]))
    straight = _lane("straight", np.column_stack([np.linspace(-2.0, 80.0, 165), np.zeros(165)]))
    left = _lane("left", np.vstack([np.column_stack([x, np.zeros(5)])[:-1], _arc(0.0, 0.0, 12.0, True)]))
    right = _lane("right", np.vstack([np.column_stack([x, np.zeros(5)])[:-1], _arc(0.0, 0.0, 8.0, False)]))
    lanes = [approach, right, straight, left]
    end = {c: rule.ego_path(_inputs(lanes, c)) for c in ("straight", "left", "right")}
    at20 = {c: p.xy[np.searchsorted(p.s, 20.0)] for c, p in end.items()}
    assert abs(at20["straight"][1]) < 1e-6 and at20["straight"][0] == pytest.approx(20.0, abs=0.1)
    assert at20["left"][1] > 8.0 and at20["right"][1] < -6.0  # on the turning connectors
    for c, p in end.items():
        assert p.s[-1] == pytest.approx(CFG.path_length_m) and np.allclose(p.xy[0], 0.0), c
    # The ego 1 m left of a straight lane: P starts at the ego and reaches the centre line after lane_join_m.
    shifted = rule.ego_path(_inputs([_lane("lane", np.column_stack([np.linspace(-10.0, 80.0, 181), np.full(181, -1.0)]))], "straight"))
    assert np.allclose(shifted.xy[0], 0.0)
    assert np.allclose(shifted.xy[shifted.s >= CFG.lane_join_m + 0.5, 1], -1.0)
    assert np.degrees(np.abs(shifted.heading)).max() < 7.0  # a gentle join, not a cut across
    assert rule.label(_inputs([], "left")).area == "straight road"  # no lane: straight ahead whatever the command
    assert np.allclose(rule.ego_path(_inputs([], "left")).xy[:, 1], 0.0)
    # A lead in the ego's lane counts, one in the lane the driven path would reach (3.5 m left) does not.
    from tpsdrive.types import Boxes

    def car_at(y: float) -> Boxes:
        return Boxes(np.array([[20.0, y, 0.0]]), np.array([[4.5, 1.9, 1.6]]), np.zeros(1), np.zeros((1, 2)),
                     np.array([0]), np.array([4]), np.array([50]), ["car"], [""])
    two = [_lane("ego", np.column_stack([np.linspace(-10.0, 80.0, 181), np.zeros(181)])),
           _lane("next", np.column_stack([np.linspace(-10.0, 80.0, 181), np.full(181, 3.5)]))]
    assert rule.label(replace(_inputs(two, "straight"), boxes=car_at(0.0))).lead == "stopped"
    assert rule.label(replace(_inputs(two, "straight"), boxes=car_at(3.5))).lead == "none"
