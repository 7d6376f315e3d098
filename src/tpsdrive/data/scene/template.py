"""The scene template s_t (paper Sec. 3.3): the vocabulary, SceneStruct, the grammar DFA a constrained decoder walks.

Template
--------
One line, eleven fields in this fixed order, each ``key: value``, separated by ``"; "``::

    s_t   := F_area "; " F_lanes "; " ... "; " F_command
    F_key := key ": " VALUE        VALUE in SceneTemplate.field_values(key)

    area: intersection; lanes: 2; crosswalk: 10-20m; lighting: day; weather: rain;
    signal: red; lead: stopped <10m; vru: crossing 10-20m; speed: 5-10m/s;
    braking: 10-20m wet; command: left                                   (one line)

=========  ====================================================================  ==================
key        values                                                                 SceneStruct attrs
=========  ====================================================================  ==================
area       intersection | t-junction | straight road | curved road | parking area area
lanes      1 | 2 | 3 | 4+ | unknown   (lanes in the ego's direction)              lanes
crosswalk  none | D                   (next crosswalk on the ego path)           crosswalk
lighting   day | night                                                            lighting
weather    clear | rain                                                           weather
signal     red | yellow | green | unknown | none   (light governing the ego)      signal
lead       none | R D,  R in stopped | slower | same | faster                     lead, lead_distance
vru        none | V D,  V in present | crossing                                   vru, vru_distance
speed      stopped | 0.5-5m/s | 5-10m/s | 10-15m/s | >15m/s   (ego)              speed
braking    B S,  B in <5m | 5-10m | 10-20m | 20-30m | >30m,  S in dry | wet        stopping_distance, surface
command    straight | left | right                                                command
=========  ====================================================================  ==================

D (distance bin along the ego path, from the ego's front bumper) is one of
``<10m | 10-20m | 20-30m | 30-50m``; nothing beyond ``lookahead_m`` (50 m) is reported.
The language is finite (every field a choice among fixed strings), so ``SceneTemplate.grammar``
is a small character-level DFA over the canonical rendering: a constrained decoder walks its
states with each vocabulary token's text (``SceneGrammar.token_transitions`` precomputes, per
state, every legal token id and the state it leads to) and may close the span exactly when
the state is accepting. ``allowed_next(prefix)`` lists the legal completions of the current
field. All template text is ASCII and the span starts with the first key, no leading space;
token texts must be the strings the tokens add in context (byte-level BPE's 'Ġ' and
SentencePiece's '▁' as spaces), not ``decode([id])`` of lone ids where that strips spaces. ``parse`` is more lenient than the grammar (any field order, any case, extra
whitespace, a trailing ';') and reports the first problem in one line naming the field, the
bad value and the legal ones; ``render(parse(text))`` is the canonical form.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product
from typing import Literal, get_args

import numpy as np

from ...constants import COMMANDS

# ---------------------------------------------------------------------------------------------
# Vocabulary: every legal word, each tuple derived from its Literal type (one source of truth).
# ---------------------------------------------------------------------------------------------
AreaType = Literal["intersection", "t-junction", "straight road", "curved road", "parking area"]
LaneCount = Literal["1", "2", "3", "4+", "unknown"]
DistanceBin = Literal["<10m", "10-20m", "20-30m", "30-50m"]
Crosswalk = Literal["none", "<10m", "10-20m", "20-30m", "30-50m"]
Lighting = Literal["day", "night"]
Weather = Literal["clear", "rain"]
SignalState = Literal["red", "yellow", "green", "unknown", "none"]
LeadRelation = Literal["none", "stopped", "slower", "same", "faster"]
VRUState = Literal["none", "present", "crossing"]
SpeedBin = Literal["stopped", "0.5-5m/s", "5-10m/s", "10-15m/s", ">15m/s"]
StoppingBin = Literal["<5m", "5-10m", "10-20m", "20-30m", ">30m"]
Surface = Literal["dry", "wet"]
Command = Literal["straight", "left", "right"]

AREA_TYPES: tuple[str, ...] = get_args(AreaType)
LANE_COUNTS: tuple[str, ...] = get_args(LaneCount)
DISTANCE_BINS: tuple[str, ...] = get_args(DistanceBin)
CROSSWALKS: tuple[str, ...] = get_args(Crosswalk)
LIGHTINGS: tuple[str, ...] = get_args(Lighting)
WEATHERS: tuple[str, ...] = get_args(Weather)
SIGNAL_STATES: tuple[str, ...] = get_args(SignalState)
LEAD_RELATIONS: tuple[str, ...] = get_args(LeadRelation)
VRU_STATES: tuple[str, ...] = get_args(VRUState)
SPEED_BINS: tuple[str, ...] = get_args(SpeedBin)
STOPPING_BINS: tuple[str, ...] = get_args(StoppingBin)
SURFACES: tuple[str, ...] = get_args(Surface)
COMMAND_NAMES: tuple[str, ...] = get_args(Command)
NONE = "none"  # the 'nothing there' value of crosswalk, signal, lead and vru
if COMMAND_NAMES != COMMANDS:
    raise ImportError(f"scene_labels Command {COMMAND_NAMES} != constants.COMMANDS {COMMANDS}")
if CROSSWALKS != (NONE, *DISTANCE_BINS):
    raise ImportError(f"scene_labels Crosswalk {CROSSWALKS} != ('none', *DistanceBin)")

# Bin edges (upper edges of all bins but the last), in the order of the tuples above.
DISTANCE_EDGES_M = (10.0, 20.0, 30.0)  # last bin: 30 m .. lookahead_m
SPEED_EDGES_MPS = (0.5, 5.0, 10.0, 15.0)
STOPPING_EDGES_M = (5.0, 10.0, 20.0, 30.0)

KEY_SEP = ": "
FIELD_SEP = "; "
PART_SEP = " "  # between the parts of a compound value ('stopped 10-20m')

LEAD_CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle")
VRU_CLASSES = ("pedestrian", "bicycle")
RIDERLESS_ATTRIBUTE = "cycle.without_rider"  # a parked bicycle is not a road user
PEDESTRIAN = "pedestrian"
PARKING_WORDS = re.compile(r"\b(parking\s+lot|parking\s+area|car\s*park)", re.IGNORECASE)
LIGHTING_KEY, WEATHER_KEY = "lighting", "weather"  # keys of Targets.scene_labels
RAIN, WET, DRY = "rain", "wet", "dry"
GRAVITY_MPS2 = 9.81
POINT_TYPE_IDS = (0, 4)  # shapely type ids of Point and MultiPoint


def bin_index(value: float, edges: Sequence[float]) -> int:
    """Index of the bin of ``value``: 0 below edges[0], i for edges[i-1] <= value < edges[i], len(edges) above."""
    return int(np.searchsorted(np.asarray(edges, dtype=np.float64), value, side="right"))


class SceneParseError(ValueError):
    """A scene text or struct breaks the template; one line naming the field, the bad value and the legal ones."""


# ---------------------------------------------------------------------------------------------
# The struct and the template
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneStruct:
    """s_t as typed values. ``lead_distance`` / ``vru_distance`` are None exactly when lead / vru is 'none'."""

    area: AreaType
    lanes: LaneCount
    crosswalk: Crosswalk
    lighting: Lighting
    weather: Weather
    signal: SignalState
    lead: LeadRelation
    lead_distance: DistanceBin | None
    vru: VRUState
    vru_distance: DistanceBin | None
    speed: SpeedBin
    stopping_distance: StoppingBin
    surface: Surface
    command: Command

    def __post_init__(self) -> None:
        for name, legal in STRUCT_VALUES.items():
            value = getattr(self, name)
            if value not in legal:
                raise SceneParseError(f"SceneStruct.{name}={value!r} is not legal; legal: {', '.join(map(str, legal))}")
        for head, dist in (("lead", "lead_distance"), ("vru", "vru_distance")):
            if (getattr(self, head) == NONE) != (getattr(self, dist) is None):
                raise SceneParseError(f"SceneStruct.{dist}={getattr(self, dist)!r} with {head}={getattr(self, head)!r}: "
                                      f"the distance is None exactly when {head} is 'none'")


# Legal values of every SceneStruct attribute (None = absent distance).
STRUCT_VALUES: dict[str, tuple] = {
    "area": AREA_TYPES, "lanes": LANE_COUNTS, "crosswalk": CROSSWALKS, "lighting": LIGHTINGS, "weather": WEATHERS,
    "signal": SIGNAL_STATES, "lead": LEAD_RELATIONS, "lead_distance": (None, *DISTANCE_BINS), "vru": VRU_STATES,
    "vru_distance": (None, *DISTANCE_BINS), "speed": SPEED_BINS, "stopping_distance": STOPPING_BINS,
    "surface": SURFACES, "command": COMMAND_NAMES,
}


@dataclass(frozen=True)
class TemplateField:
    """One ``key: value`` field. Its value renders ``attrs`` (SceneStruct attributes) joined by PART_SEP.

    choices[i]: the legal values of attrs[i]. bare: values of attrs[0] rendered alone, the other
    attrs then being None ('none' of lead / vru).
    """

    key: str
    attrs: tuple[str, ...]
    choices: tuple[tuple[str, ...], ...]
    bare: tuple[str, ...] = ()

    def parts_of(self) -> dict[str, dict[str, str | None]]:
        """Every legal value text (vocabulary order) -> the SceneStruct attribute values it stands for."""
        out = {}
        for head in self.choices[0]:
            if head in self.bare:
                out[head] = {self.attrs[0]: head, **dict.fromkeys(self.attrs[1:])}
                continue
            for rest in product(*self.choices[1:]):
                out[PART_SEP.join((head, *rest))] = dict(zip(self.attrs, (head, *rest)))
        return out

    def values(self) -> tuple[str, ...]:
        """Every legal value text, in vocabulary order."""
        return tuple(self.parts_of())

    def render(self, struct: SceneStruct) -> str:
        head = getattr(struct, self.attrs[0])
        if head in self.bare:
            return head
        return PART_SEP.join(getattr(struct, a) for a in self.attrs)


TEMPLATE_FIELDS: tuple[TemplateField, ...] = (
    TemplateField("area", ("area",), (AREA_TYPES,)),
    TemplateField("lanes", ("lanes",), (LANE_COUNTS,)),
    TemplateField("crosswalk", ("crosswalk",), (CROSSWALKS,)),
    TemplateField("lighting", ("lighting",), (LIGHTINGS,)),
    TemplateField("weather", ("weather",), (WEATHERS,)),
    TemplateField("signal", ("signal",), (SIGNAL_STATES,)),
    TemplateField("lead", ("lead", "lead_distance"), (LEAD_RELATIONS, DISTANCE_BINS), bare=(NONE,)),
    TemplateField("vru", ("vru", "vru_distance"), (VRU_STATES, DISTANCE_BINS), bare=(NONE,)),
    TemplateField("speed", ("speed",), (SPEED_BINS,)),
    TemplateField("braking", ("stopping_distance", "surface"), (STOPPING_BINS, SURFACES)),
    TemplateField("command", ("command",), (COMMAND_NAMES,)),
)


class SceneGrammar:
    """Character-level DFA of the canonical renderings (every legal s_t text, nothing else).

    States are ints, 0 the start. transitions[state]: char -> next state. A text is legal iff
    walking it from 0 ends in ``accepting``. field_starts[i]: the state at which field i's key
    begins; field_of[state]: the field a state belongs to (its index into TEMPLATE_FIELDS).
    """

    def __init__(self, template_fields: Sequence[TemplateField]) -> None:
        self.transitions: list[dict[str, int]] = [{}]
        self.field_of: list[int] = [0]
        starts = [0]
        for i, fld in enumerate(template_fields):
            ends = []
            for value in fld.values():
                state = starts[i]
                for ch in f"{fld.key}{KEY_SEP}{value}":
                    state = self.transitions[state].get(ch) or self._add(state, ch, i)
                ends.append(state)
            if i + 1 == len(template_fields):
                self.accepting = frozenset(ends)
                break
            shared = self._new(i)  # every value end reaches the same separator chain
            for end in ends:
                self.transitions[end][FIELD_SEP[0]] = shared
            state = shared
            for j, ch in enumerate(FIELD_SEP[1:], start=2):
                state = self._add(state, ch, i + 1 if j == len(FIELD_SEP) else i)
            starts.append(state)
        self.field_starts: tuple[int, ...] = tuple(starts)
        self.keys = tuple(f.key for f in template_fields)

    def _new(self, field_index: int) -> int:
        self.transitions.append({})
        self.field_of.append(field_index)
        return len(self.transitions) - 1

    def _add(self, state: int, ch: str, field_index: int) -> int:
        nxt = self._new(field_index)
        self.transitions[state][ch] = nxt
        return nxt

    @property
    def num_states(self) -> int:
        return len(self.transitions)

    def step(self, state: int, text: str) -> int | None:
        """The state after reading ``text`` from ``state``; None as soon as a character is illegal."""
        for ch in text:
            state = self.transitions[state].get(ch)
            if state is None:
                return None
        return state

    def allowed_chars(self, state: int) -> str:
        """The legal next characters at ``state`` (sorted; '' when the text is complete)."""
        return "".join(sorted(self.transitions[state]))

    def is_accepting(self, state: int) -> bool:
        return state in self.accepting

    def completions(self, state: int) -> tuple[str, ...]:
        """Every legal continuation from ``state`` to the end of its field (separator included).

        A continuation stops at the next field's start state or at an accepting state with no
        way on; sorted. () from a complete text.
        """
        out: list[str] = []
        stack = [(state, "")]
        while stack:
            st, text = stack.pop()
            if text and st in self.field_starts:
                out.append(text)
                continue
            if st in self.accepting and text:
                out.append(text)
            stack.extend((nxt, text + ch) for ch, nxt in self.transitions[st].items())
        return tuple(sorted(out))

    def token_transitions(self, token_texts: Sequence[str]) -> list[dict[int, int]]:
        """For each state, the legal tokens and where they lead: result[state][token_id] = next state.

        token_texts[i] is the decoded text of vocabulary token i (empty texts, e.g. special
        tokens, are never legal). A token is legal at a state iff its whole text walks the DFA;
        a constrained decoder masks every other logit and, at an accepting state, also allows
        the span's closing token. Built by walking a trie of the vocabulary against the DFA,
        so the cost grows with the legal strings, not with states x vocabulary.
        """
        root: dict = {}
        for tid, text in enumerate(token_texts):
            if not text:
                continue
            node = root
            for ch in text:
                node = node.setdefault(ch, {})
            node.setdefault(None, []).append(tid)  # key None: ids of the tokens ending here
        table: list[dict[int, int]] = [{} for _ in self.transitions]
        for start in range(self.num_states):
            stack = [(start, root)]
            while stack:
                st, node = stack.pop()
                for ch, child in node.items():
                    if ch is None:
                        continue
                    nxt = self.transitions[st].get(ch)
                    if nxt is None:
                        continue
                    for tid in child.get(None, ()):
                        table[start][tid] = nxt
                    stack.append((nxt, child))
        return table


class SceneTemplate:
    """The s_t template: canonical rendering, parser / validator, vocabulary per field, grammar."""

    def __init__(self, template_fields: Sequence[TemplateField] = TEMPLATE_FIELDS) -> None:
        self.fields: tuple[TemplateField, ...] = tuple(template_fields)
        self.keys: tuple[str, ...] = tuple(f.key for f in self.fields)
        self._by_key = {f.key: f for f in self.fields}
        self._parts = {f.key: f.parts_of() for f in self.fields}
        self.grammar = SceneGrammar(self.fields)

    # --- vocabulary ---
    def field_values(self, key: str) -> tuple[str, ...]:
        """Every legal value text of field ``key`` (e.g. 'lead' -> ('none', 'stopped <10m', ...))."""
        return self._field(key).values()

    def vocabulary(self) -> tuple[str, ...]:
        """Every distinct word of the template texts (keys and value parts), sorted."""
        words = set()
        for fld in self.fields:
            words.add(fld.key)
            for value in fld.values():
                words.update(value.split(PART_SEP))
        return tuple(sorted(words))

    def _field(self, key: str) -> TemplateField:
        if key not in self._by_key:
            raise SceneParseError(f"unknown scene field {key!r}; fields: {', '.join(self.keys)}")
        return self._by_key[key]

    # --- text <-> struct ---
    def render(self, struct: SceneStruct) -> str:
        """The canonical one-line text of ``struct`` (deterministic; parses back to ``struct``)."""
        return FIELD_SEP.join(f"{f.key}{KEY_SEP}{f.render(struct)}" for f in self.fields)

    def errors(self, text: str) -> list[str]:
        """Every problem of ``text``, one line each (empty when it parses)."""
        problems: list[str] = []
        self._parse(text, problems)
        return problems

    def parse(self, text: str) -> SceneStruct:
        """``text`` -> SceneStruct, or SceneParseError naming the first bad field / value and the legal ones.

        Lenient about form, strict about content: fields in any order, case ignored, runs of
        whitespace collapsed, an empty last segment (a trailing ';') ignored; every key exactly
        once, every value from its field's list.
        """
        problems: list[str] = []
        struct = self._parse(text, problems)
        if problems:
            raise SceneParseError(problems[0])
        return struct

    def _parse(self, text: str, problems: list[str]) -> SceneStruct | None:
        if not isinstance(text, str):
            problems.append(f"scene text must be a str, got {type(text).__name__}")
            return None
        segments = [" ".join(seg.split()).lower() for seg in text.split(FIELD_SEP.strip())]
        if segments and not segments[-1]:
            segments.pop()
        attrs: dict[str, str | None] = {}
        seen: set[str] = set()
        for seg in segments:
            key, sep, value = seg.partition(KEY_SEP.strip())
            key, value = key.strip(), value.strip()
            if not sep:
                problems.append(f"scene segment {seg!r} has no '{KEY_SEP.strip()}' (expected 'key{KEY_SEP}value'); fields: {', '.join(self.keys)}")
                continue
            if key not in self._by_key:
                problems.append(f"unknown scene field {key!r}; fields: {', '.join(self.keys)}")
                continue
            if key in seen:
                problems.append(f"scene field {key!r} appears twice")
                continue
            seen.add(key)
            parts = self._parts[key].get(value)
            if parts is None:
                problems.append(f"scene field {key!r}: value {value!r} is not legal; legal: {', '.join(self.field_values(key))}")
                continue
            attrs.update(parts)
        missing = [k for k in self.keys if k not in seen]
        if missing and not problems:
            problems.append(f"scene field {missing[0]!r} is missing (missing: {', '.join(missing)})")
        if problems:
            return None
        return SceneStruct(**attrs)

    # --- incremental (constrained decoding) ---
    def is_prefix(self, text: str) -> bool:
        """True iff ``text`` begins some canonical rendering."""
        return self.grammar.step(0, text) is not None

    def is_complete(self, text: str) -> bool:
        state = self.grammar.step(0, text)
        return state is not None and self.grammar.is_accepting(state)

    def allowed_next(self, prefix: str) -> tuple[str, ...]:
        """The legal continuations of canonical ``prefix`` to the end of its current field.

        allowed_next('') -> ('area: curved road; ', 'area: intersection; ', ...);
        allowed_next('area: intersection; lanes: ') -> ('1; ', '2; ', '3; ', '4+; ', 'unknown; ');
        () once the text is complete. SceneParseError when ``prefix`` is not a legal prefix.
        """
        g = self.grammar
        state = 0
        for pos, ch in enumerate(prefix):
            nxt = g.transitions[state].get(ch)
            if nxt is None:
                key = self.keys[g.field_of[state]]
                legal = g.completions(state)
                raise SceneParseError(f"scene prefix is illegal at character {pos} ({prefix[pos:pos + 12]!r}) in field {key!r}; "
                                      f"legal continuations: {', '.join(repr(c) for c in legal[:12])}")
            state = nxt
        return g.completions(state)

    def prompt_spec(self) -> str:
        """The format and every legal value, as lines for a VLM prompt."""
        lines = [f"{f.key}{KEY_SEP}" + " | ".join(f.values()) for f in self.fields]
        return "\n".join(lines)


