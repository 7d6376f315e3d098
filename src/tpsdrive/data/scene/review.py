"""The review file of s_t labels: rule and VLM labels side by side (JSONL) for manual inspection, and the curated result.

See vlm_labeler.py's docstring for the workflow.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Literal, get_args

from ...fileio import atomic_text
from .rules import LabelInputs, RuleLabeler, scene_description
from .template import SceneParseError, SceneStruct, SceneTemplate
from .vlm_labeler import STATUSES, Status, VLMLabeler, VLMResult, context_metadata, one_line

# ---------------------------------------------------------------------------------------------
# Review file
# ---------------------------------------------------------------------------------------------
REVIEW_FORMAT = "tpsdrive.scene_review/1"
Decision = Literal["", "rule", "vlm", "edited"]  # '' = not reviewed yet
DECISIONS: tuple[str, ...] = get_args(Decision)


@dataclass
class ReviewRecord:
    """One sample for manual inspection.

    rule_label / vlm_label: canonical texts ('' when that labeler gave none; vlm_label holds
    the raw model text when it did not parse). disagreements: template key -> [rule value,
    VLM value] for the fields they differ on (only when both parsed). The reviewer fills
    decision ('rule' | 'vlm' | 'edited') and, for 'edited', final_label (any parsable text).
    """

    sample_token: str
    rule_label: str
    vlm_label: str
    status: Status
    error: str = ""
    disagreements: dict[str, list[str]] = field(default_factory=dict)
    decision: Decision = ""
    final_label: str = ""
    note: str = ""


def disagreements(a: SceneStruct, b: SceneStruct, template: SceneTemplate | None = None) -> dict[str, list[str]]:
    """Template key -> [value in a, value in b] for every field where the two differ."""
    template = template or SceneTemplate()
    return {f.key: [f.render(a), f.render(b)] for f in template.fields if f.render(a) != f.render(b)}


def build_review_records(rule_labels: Mapping[str, SceneStruct], vlm_results: Iterable[VLMResult],
                         template: SceneTemplate | None = None) -> list[ReviewRecord]:
    """One record per VLM result (in its order), beside the rule label of the same sample token."""
    template = template or SceneTemplate()
    out = []
    for res in vlm_results:
        rule = rule_labels.get(res.sample_token)
        rule_text = template.render(rule) if rule is not None else ""
        vlm_text = template.render(res.struct) if res.struct is not None else res.text
        diff = disagreements(rule, res.struct, template) if rule is not None and res.struct is not None else {}
        out.append(ReviewRecord(res.sample_token, rule_text, vlm_text, res.status, res.error, diff))
    return out


def write_review_file(path: str, records: Sequence[ReviewRecord], template: SceneTemplate | None = None) -> None:
    """JSONL: a header {'format', 'fields', 'decisions'}, then one record per line (atomic write)."""
    template = template or SceneTemplate()
    header = {"format": REVIEW_FORMAT, "fields": list(template.keys), "decisions": list(DECISIONS)}
    atomic_text(path, json.dumps(header) + "\n"
                + "".join(json.dumps(asdict(rec), ensure_ascii=False) + "\n" for rec in records))


def read_review_file(path: str) -> list[ReviewRecord]:
    """The records of a review file; SceneParseError naming file:line on a malformed line."""
    return [rec for _, rec in _review_lines(path)]


def _review_lines(path: str) -> list[tuple[int, ReviewRecord]]:
    """(line number, record) of every record line; blank lines are skipped."""
    names = {f.name for f in fields(ReviewRecord)}
    with open(path) as f:
        lines = f.read().splitlines()
    numbered = [(n, line) for n, line in enumerate(lines, start=1) if line.strip()]
    if not numbered:
        raise SceneParseError(f"{path}: empty review file (expected a {REVIEW_FORMAT!r} header line)")
    out = []
    for i, (n, line) in enumerate(numbered):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise SceneParseError(f"{path}:{n}: not valid JSON ({e.msg})") from None
        if i == 0:
            if not isinstance(obj, dict) or obj.get("format") != REVIEW_FORMAT:
                raise SceneParseError(f"{path}:{n}: expected a header with format {REVIEW_FORMAT!r}, got {one_line(line, 120)}")
            continue
        if not isinstance(obj, dict) or "sample_token" not in obj or set(obj) - names:
            raise SceneParseError(f"{path}:{n}: expected a review record with fields {sorted(names)}, got {one_line(line, 120)}")
        if obj.get("decision", "") not in DECISIONS or obj.get("status") not in STATUSES:
            raise SceneParseError(f"{path}:{n}: decision {obj.get('decision')!r} / status {obj.get('status')!r}; "
                                  f"legal decisions: {DECISIONS}, statuses: {STATUSES}")
        try:
            out.append((n, ReviewRecord(**obj)))
        except TypeError as e:  # a required field is missing
            raise SceneParseError(f"{path}:{n}: {e}") from None
    return out


def load_reviewed(path: str, template: SceneTemplate | None = None,
                  accept_agreements: bool = False) -> dict[str, SceneStruct]:
    """Sample token -> curated SceneStruct from a reviewed file.

    decision 'rule' / 'vlm' takes that label, 'edited' the reviewer's final_label; pending
    records are skipped, unless ``accept_agreements`` and the VLM label parsed and agrees with
    the rule label on every field. A decision whose label does not parse raises
    SceneParseError naming file:line, the token and the template's complaint.
    """
    template = template or SceneTemplate()
    out: dict[str, SceneStruct] = {}
    for n, rec in _review_lines(path):
        if rec.decision == "":
            if not (accept_agreements and rec.status == "ok" and rec.rule_label and not rec.disagreements):
                continue
            text = rec.vlm_label
        else:
            text = {"rule": rec.rule_label, "vlm": rec.vlm_label, "edited": rec.final_label}[rec.decision]
        try:
            out[rec.sample_token] = template.parse(text)
        except SceneParseError as e:
            raise SceneParseError(f"{path}:{n}: sample {rec.sample_token}, decision {rec.decision or 'auto'!r}: {e}") from None
    return out


def label_reader(reader, indices: Iterable[int] | None = None, rule: RuleLabeler | None = None,
                 vlm: VLMLabeler | None = None) -> tuple[dict[str, SceneStruct], list[VLMResult]]:
    """Rule labels (and VLM results, when ``vlm`` is given) for keyframes of a NuScenesReader."""
    rule = rule or RuleLabeler()
    rules, results = {}, []
    for i in range(len(reader)) if indices is None else indices:
        sample, targets = reader[i]
        description = scene_description(reader, sample)
        rules[sample.token] = rule.label(LabelInputs.at(sample, targets, description))
        if vlm is not None:
            results.append(vlm.label(sample, context_metadata(sample, description)))
    return rules, results
