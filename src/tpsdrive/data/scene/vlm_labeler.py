"""The VLM labeler of s_t: a vision-language model (local transformers or an HTTP endpoint) asked for the template line.

VLM labeler and review file
---------------------------
``VLMLabeler`` asks a vision-language model — a local transformers model
(``TransformersBackend``) or an OpenAI-compatible chat-completions endpoint
(``HTTPChatBackend``, stdlib urllib) — for the template line, given the camera images, a
prompt that lists every key and legal value, and contextual metadata (scene description,
command, ego speed). Its output is parsed; a backend or parse failure becomes a
``VLMResult`` with status and reason, never an exception. ``build_review_records`` pairs rule
and VLM labels per sample with their per-field disagreements; ``write_review_file`` writes them
as JSONL (a header line, then one record per sample) for manual inspection; a reviewer sets
each record's ``decision`` ('rule' | 'vlm' | 'edited' with ``final_label``), and
``load_reviewed`` returns the curated SceneStructs.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import urllib.error
import urllib.request
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal, get_args

from PIL import Image

from ...constants import CAMERA_CHANNELS
from ...keys import INPUT_IDS
from ...types import Sample
from .rules import RuleConfig
from .template import FIELD_SEP, KEY_SEP, SceneParseError, SceneStruct, SceneTemplate

# ---------------------------------------------------------------------------------------------
# The VLM labeler
# ---------------------------------------------------------------------------------------------
SceneBackend = Callable[[list[Image.Image], str], str]  # (camera images, prompt) -> model text

PROMPT_HEADER = (
    "You annotate driving scenes for an autonomous-driving planner. The images are the ego "
    "vehicle's surround cameras ({cameras}). Describe the scene in exactly one line of the "
    "form 'key: value; key: value; ...' with these keys in this order, each value taken "
    "verbatim from its list:"
)
PROMPT_GLOSSARY = (
    "Distances are along the ego's path from its front bumper (nothing beyond {lookahead_m:g} m). lanes: "
    "lanes in the ego's direction. signal: the traffic light governing the ego's lane. lead: the "
    "nearest vehicle ahead in the ego's lane and its speed relative to the ego. vru: pedestrians or "
    "cyclists near the path ahead ('crossing' if crossing it). braking: the ego's stopping distance "
    "at its current speed ({reaction_time_s:g} s reaction, then full braking) and the road surface. Answer with the "
    "line only."
)


@dataclass(frozen=True)
class VLMLabelerConfig:
    """What the VLM sees: which cameras (nuScenes order), at what size."""

    cameras: tuple[str, ...] = CAMERA_CHANNELS
    image_max_side: int = 512  # images are downscaled so that their longer side is at most this (pixels)

    def __post_init__(self) -> None:
        bad = [c for c in self.cameras if c not in CAMERA_CHANNELS]
        if bad or not self.cameras:
            raise ValueError(f"{self.cameras=}: expected a non-empty subset of {CAMERA_CHANNELS}")
        if self.image_max_side < 32:
            raise ValueError(f"{self.image_max_side=} must be >= 32")


@dataclass(frozen=True)
class HTTPEndpointConfig:
    """An OpenAI-compatible chat-completions endpoint (vLLM, SGLang, llama.cpp server, a hosted API).

    url: the full chat-completions URL. api_key_env: the NAME of the environment variable that
    holds the API key (sent as 'Authorization: Bearer ...'); '' or an unset variable sends none.
    """

    url: str = "http://localhost:8000/v1/chat/completions"
    model: str = "Qwen3.5-27B"  # the model name the server knows (the paper annotates with Qwen3.5-27B)
    api_key_env: str = "OPENAI_API_KEY"  # name of the environment variable holding the key
    timeout_s: float = 120.0  # per request
    max_tokens: int = 160  # the template line is ~60 tokens; room for a short preamble
    temperature: float = 0.0  # greedy: annotations must be reproducible
    retries: int = 1  # extra attempts after a failed request
    jpeg_quality: int = 90  # of the images sent as data URLs

    def __post_init__(self) -> None:
        if not self.url.startswith(("http://", "https://")):
            raise ValueError(f"{self.url=} must be an http(s) URL")
        if self.timeout_s <= 0 or self.max_tokens < 1 or self.retries < 0:
            raise ValueError(f"{self.timeout_s=} must be > 0, {self.max_tokens=} >= 1, {self.retries=} >= 0")


class VLMBackendError(RuntimeError):
    """The model could not produce text (one line: what failed and why)."""


def one_line(text: object, limit: int = 300) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _jpeg_data_url(image: Image.Image, quality: int) -> str:
    buf = io.BytesIO()
    image.convert("RGB").save(buf, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


class HTTPChatBackend:
    """(images, prompt) -> text through an OpenAI-compatible ``POST /chat/completions`` (stdlib urllib).

    One user message holding the images as base64 JPEG data URLs, then the prompt; greedy
    (temperature 0 by default); the answer is ``choices[0].message.content``.
    """

    def __init__(self, config: HTTPEndpointConfig) -> None:
        self.config = config

    def request_body(self, images: list[Image.Image], prompt: str) -> dict:
        cfg = self.config
        content = [{"type": "image_url", "image_url": {"url": _jpeg_data_url(im, cfg.jpeg_quality)}} for im in images]
        content.append({"type": "text", "text": prompt})
        return {"model": cfg.model, "messages": [{"role": "user", "content": content}],
                "max_tokens": cfg.max_tokens, "temperature": cfg.temperature}

    def __call__(self, images: list[Image.Image], prompt: str) -> str:
        cfg = self.config
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(cfg.api_key_env, "") if cfg.api_key_env else ""
        if key:
            headers["Authorization"] = f"Bearer {key}"
        data = json.dumps(self.request_body(images, prompt)).encode("utf-8")
        error = ""
        for _ in range(cfg.retries + 1):
            req = urllib.request.Request(cfg.url, data=data, headers=headers, method="POST")
            try:
                with urllib.request.urlopen(req, timeout=cfg.timeout_s) as resp:
                    raw = resp.read()
            except urllib.error.HTTPError as e:
                error = f"HTTP {e.code} from {cfg.url}: {one_line(e.read().decode('utf-8', 'replace'), 160)}"
                continue
            except (urllib.error.URLError, TimeoutError, OSError) as e:
                error = f"request to {cfg.url} failed: {one_line(getattr(e, 'reason', e), 160)}"
                continue
            return self._content(raw)
        raise VLMBackendError(error)

    def _content(self, raw: bytes) -> str:
        try:
            payload = json.loads(raw)
            content = payload["choices"][0]["message"]["content"]
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise VLMBackendError(f"{self.config.url} answered non-JSON: {one_line(raw[:200])}") from None
        except (KeyError, IndexError, TypeError):
            raise VLMBackendError(f"{self.config.url} answered JSON without choices[0].message.content: "
                                  f"{one_line(raw[:200])}") from None
        if isinstance(content, list):  # some servers return content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str):
            raise VLMBackendError(f"{self.config.url} answered a {type(content).__name__} as message content")
        return content


class TransformersBackend:
    """(images, prompt) -> text with a local transformers vision-language model (greedy ``generate``).

    model: e.g. an ``AutoModelForImageTextToText``; processor: anything with the processor API
    ``apply_chat_template(messages, add_generation_prompt=True, tokenize=True, return_dict=True,
    return_tensors='pt')`` and ``batch_decode`` — an ``AutoProcessor`` or the project's own
    wrapper where torchvision is missing. ``from_pretrained`` builds both from a local folder
    (never a download).
    """

    def __init__(self, model, processor, max_new_tokens: int = 160) -> None:
        self.model, self.processor, self.max_new_tokens = model, processor, int(max_new_tokens)

    @classmethod
    def from_pretrained(cls, path: str, max_new_tokens: int = 160, **model_kwargs) -> TransformersBackend:
        from transformers import AutoModelForImageTextToText, AutoProcessor

        processor = AutoProcessor.from_pretrained(path, local_files_only=True)
        model = AutoModelForImageTextToText.from_pretrained(path, local_files_only=True, **model_kwargs)
        return cls(model.eval(), processor, max_new_tokens)

    def __call__(self, images: list[Image.Image], prompt: str) -> str:
        content = [{"type": "image", "image": im} for im in images] + [{"type": "text", "text": prompt}]
        inputs = self.processor.apply_chat_template([{"role": "user", "content": content}], add_generation_prompt=True,
                                                    tokenize=True, return_dict=True, return_tensors="pt")
        device = getattr(self.model, "device", None)
        if device is not None and hasattr(inputs, "to"):
            inputs = inputs.to(device)
        out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        prompt_len = inputs[INPUT_IDS].shape[1]
        return self.processor.batch_decode(out[:, prompt_len:], skip_special_tokens=True)[0]


Status = Literal["ok", "parse_error", "backend_error"]
STATUSES: tuple[str, ...] = get_args(Status)


@dataclass
class VLMResult:
    """One VLM annotation: the raw text, the parsed struct (None on failure), status and reason."""

    sample_token: str
    text: str
    struct: SceneStruct | None
    status: Status
    error: str = ""


def extract_scene_line(text: str, template: SceneTemplate) -> str:
    """The template line inside a model answer, from the first '<first key>:' on.

    Chat models wrap answers (prose, code fences, quotes) or put one field per line; this
    returns that first line, or — when the next lines each hold one 'key: value' — those lines
    joined by FIELD_SEP. The whole stripped text when the first key is absent (parsing then
    says what is wrong).
    """
    text = text.strip()
    m = re.search(rf"\b{re.escape(template.keys[0])}\s*{re.escape(KEY_SEP.strip())}", text, re.IGNORECASE)
    if m is None:
        return text.strip("`'\" ")
    lines = [ln.split("`")[0].strip().strip("'\"").strip().rstrip(FIELD_SEP.strip()).strip()  # a closing fence ends the answer
             for ln in text[m.start():].split("```")[0].splitlines()]
    lines = [ln for ln in lines if ln]
    keyed = []
    for ln in lines:
        key = ln.partition(KEY_SEP.strip())[0].strip().lower()
        if key not in template.keys or FIELD_SEP.strip() in ln:
            break
        keyed.append(ln)
    return FIELD_SEP.join(keyed) if len(keyed) > 1 else lines[0]


class VLMLabeler:
    """Asks a backend for s_t from camera images + metadata; validates; reports failures instead of raising."""

    def __init__(self, backend: SceneBackend, template: SceneTemplate | None = None,
                 config: VLMLabelerConfig | None = None, rules: RuleConfig | None = None) -> None:
        self.backend = backend
        self.template = template or SceneTemplate()
        self.config = config or VLMLabelerConfig()
        self.rules = rules or RuleConfig()  # the definitions the prompt states (horizon, reaction time)

    def prompt(self, metadata: Mapping[str, str]) -> str:
        """Task, every key with its legal values, the definitions, then the metadata line."""
        glossary = PROMPT_GLOSSARY.format(lookahead_m=self.rules.lookahead_m, reaction_time_s=self.rules.reaction_time_s)
        parts = [PROMPT_HEADER.format(cameras=", ".join(self.config.cameras)), self.template.prompt_spec(), glossary]
        if metadata:
            parts.append("Context: " + "; ".join(f"{k}: {v}" for k, v in metadata.items()))
        return "\n".join(parts)

    def images(self, sample: Sample) -> list[Image.Image]:
        out = []
        for ch in self.config.cameras:
            im = Image.fromarray(sample.cameras[ch].image)
            im.thumbnail((self.config.image_max_side, self.config.image_max_side))
            out.append(im)
        return out

    def label(self, sample: Sample, metadata: Mapping[str, str] | None = None) -> VLMResult:
        """One sample; ``metadata`` (see ``context_metadata``) goes into the prompt."""
        try:
            text = self.backend(self.images(sample), self.prompt(metadata or {}))
        except Exception as e:  # noqa: BLE001 - any backend failure is reported per sample, not raised
            return VLMResult(sample.token, "", None, "backend_error", one_line(f"{type(e).__name__}: {e}"))
        if not isinstance(text, str):
            return VLMResult(sample.token, repr(text), None, "backend_error", f"backend returned {type(text).__name__}, expected str")
        try:
            struct = self.template.parse(extract_scene_line(text, self.template))
        except SceneParseError as e:
            return VLMResult(sample.token, text, None, "parse_error", str(e))
        return VLMResult(sample.token, text, struct, "ok")


def context_metadata(sample: Sample, description: str = "") -> dict[str, str]:
    """The contextual metadata a VLM annotator gets beside the images (no ground-truth boxes or map)."""
    meta = {"navigation command": sample.command_name, "ego speed": f"{sample.kinematics.speed:.1f} m/s"}
    if description:
        meta["scene description"] = description
    return meta


