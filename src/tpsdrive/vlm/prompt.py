"""The token sequence of one TPS-Drive sample (paper Sec. 3.3), built, batched and parsed back.

One concept over ~610 lines: `SequenceBuilder` and the batch keys of the sequence it builds.

    builder = SequenceBuilder.from_backbone(bb, PromptConfig(), num_cells=N)
    seq = builder.build(images, current_codes, command, kinematics, scene, future_codes)   # training
    pre = builder.build_prefix(images, current_codes, command, kinematics)                  # inference
    batch = builder.collate([seq, ...], residual_codes=..., trajectory=...)                  # dict of tensors
    struct, codes = builder.parse(ids)                                                       # ids -> (s_t, z)

Layout (one row per segment; `[...]` only with the flag named beside it)
----------------------------------------------------------------------------
::

    [<|im_start|>user\\n]                                                  chat_format
    {task_prompt}\\n
    [Cameras:\\n {front}: <|vision_start|> <|image_pad|> x n_c <|vision_end|>\\n  ...]  cameras != ()
    Bird's-eye view: <bev> <bev_z(1)_t,1> ... <bev_z(1)_t,N> </bev>\\n           current BEV B_t
    Navigation command: turn left.\\n                                      command c
    [Ego status: velocity (vx, vy) m/s, acceleration (ax, ay) m/s2, yaw rate w rad/s.\\n]  ego_status (TPS-Drive*)
    [<|im_end|>\\n<|im_start|>assistant\\n]                                chat_format
    <scene>                                        <- last prompt token; prefix_len = its index + 1
    s_t text (SceneTemplate.render)                   supervised: L_scene     scene_span = [start, end)
    </scene>                                          supervised marker
    <world>                                           supervised marker
    <bev_z(1)_t+dt,1> ... <bev_z(1)_t+dt,N>            supervised: L_world     world_positions (N,)
    </world>                                          supervised marker
    <action> {action_prompt}                          action_positions (A,): the planner reads them

Every segment is tokenised on its own and the id lists are concatenated, so each span's
positions are known exactly and the prefix of `build` is bit-identical to `build_prefix`. The
scene text is tokenised exactly as `tokenizer(scene_text)` (no leading space), the form the
constrained decoder's grammar walks. Codes are the primary codes (level 0 of
`AgentCentricTokenizer.encode`) of one BEV map in raster (row-major) order: (H', W') grids are
flattened with `reshape(-1)`; z(1)_n is cell n = row * W' + col.

Labels are aligned with input_ids (labels[p] = input_ids[p] at supervised positions, -100
elsewhere); the model shifts: the hidden state at p - 1 predicts labels[p]. Supervised: the
scene tokens, the N future codes and, with `supervise_markers`, the four structural tokens
after the prompt (`</scene> <world> </world> <action>`: a decoder without constraints then
emits the structure itself; the constrained decoder forces them either way).
world_positions[n] is the position whose INPUT token is z(1)_n: the hidden state there has
just read cell n's primary code (the residual heads g_l read it); the state at
world_positions[n] - 1 predicts z(1)_n.

Token counts (`SequenceBuilder.count`, exact; the tiny tokenizer of `build_tiny_tokenizer`,
default PromptConfig, a scene text of 81 tokens — 81 to ~110 depending on the values):

    setting                                 N = 625                      N = 16 (tests)
    no cameras                              1420 (prompt 710 = 85 + N)   202
    no cameras, ego status (TPS-Drive*)     1490                         272
    6 cameras 256 x 144 (demo renders)      2340 (+920: 144 per image)   1122
    6 cameras, image_max_pixels=128*72      1668 (+248: 32 per image)    450

i.e. total = 170 + 2N + image tokens (+70 with ego status) here; a camera adds its image
tokens t*h*w / m^2 (h*w / 256 pixels for the tiny processor: patch 8, merge 2) + ~5.

Batches (`collate`): keys are the constants below, right padding by default (left for
generation prefixes); index tensors are shifted with the padding and padded with
PAD_POSITION under a False mask.

    INPUT_IDS / ATTENTION_MASK / LABELS    (B, T) long
    PIXEL_VALUES                           (P, C*tp*p*p) float, images of all samples in order
    IMAGE_GRID_THW                         (I, 3) long
    PREFIX_LEN                             (B,)   long   first generated position of each row
    SCENE_POSITIONS / SCENE_MASK           (B, S) long / bool
    WORLD_POSITIONS                        (B, N) long   (N equal over the batch)
    ACTION_POSITIONS / ACTION_MASK         (B, A)
    MARKER_POSITIONS / MARKER_MASK         (B, M)
    COND_POSITIONS / COND_MASK             (B, N + S + A) f_t = [world, scene, action], per row packed
    RESIDUAL_CODES                         (B, L-1, N) long  targets of the residual heads (optional)
    CURRENT_RESIDUAL_CODES                 (B, L-1, N) long  the residual codes of B_t, the residual
                                           persistence prior's input (optional)
    CURRENT_MOTION                         (B, n) float      B_t's ego-motion planes' values, the motion
                                           inputs (optional)
    TRAJECTORY / TRAJECTORY_VALID          (B, 8, 3) float / (B, 8) bool (optional)
    EGO_STATUS                             (B, 5) float (vx, vy, ax, ay, yaw rate), the planner's ego
                                           input with PlannerConfig.ego_dim = 5 (optional)
    COMMAND                                (B,)   long   the navigation command each prompt states
                                           (index into COMMANDS), the planner's command input
                                           with PlannerConfig.num_commands > 0 (always present)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from PIL import Image

from ..constants import CAMERA_CHANNELS, COMMANDS
from ..data.scene.template import STRUCT_VALUES, SceneStruct, SceneTemplate
from ..keys import (
    ACTION_MASK,
    ACTION_POSITIONS,
    ATTENTION_MASK,
    COMMAND,
    COND_MASK,
    COND_POSITIONS,
    CURRENT_MOTION,
    CURRENT_RESIDUAL_CODES,
    EGO_STATUS,
    IMAGE_GRID_THW,
    INPUT_IDS,
    LABELS,
    MARKER_MASK,
    MARKER_POSITIONS,
    PIXEL_VALUES,
    PREFIX_LEN,
    RESIDUAL_CODES,
    SCENE_MASK,
    SCENE_POSITIONS,
    TRAJECTORY,
    TRAJECTORY_VALID,
    WORLD_POSITIONS,
)
from ..types import CameraImage, EgoKinematics, Sample
from .positions import BEV_POSITIONS
from .tiny_tokenizer import IM_END, IM_START
from .vocab import ACTION, BEV_CLOSE, BEV_OPEN, SCENE_CLOSE, SCENE_OPEN, WORLD_CLOSE, WORLD_OPEN, SpatialVocab

IGNORE_INDEX = -100
PAD_POSITION = 0  # index value under a False mask

# (the batch keys are in tpsdrive.keys)

DEFAULT_TASK_PROMPT = ("You are the planner of an autonomous vehicle. First describe the scene, then forecast the "
                       "world, then plan the action.")
COMMAND_TEXT = {"straight": "go straight", "left": "turn left", "right": "turn right"}
PADDING_SIDES = ("right", "left")


@dataclass(frozen=True)
class PromptConfig:
    """What the prompt holds.

    cameras: channels (CAMERA_CHANNELS names) whose images enter the sequence, in this order;
        () drops images entirely (the CPU demo's cheap setting).
    image_max_pixels: per-image pixel budget; larger images are downscaled (aspect kept,
        bilinear) before the image processor, which then rounds to its patch grid. None: the
        processor's own bounds only.
    ego_status: put the ego kinematics k_t in the prompt (TPS-Drive*, the ego-status variant).
    chat_format: wrap the prompt as a Qwen chat turn (user ... <|im_end|>, then assistant).
    task_prompt: the task prompt p.
    camera_labels: a "front: " label before each image.
    action_prompt: text after `<action>` (the action start prompt p_start); "" = the marker alone.
    supervise_markers: supervise `</scene> <world> </world> <action>` (see module docstring).
    bev_positions: M-RoPE positions of the two maps' cells: "grid" (default) puts the current
        and the forecast map on one (t, h, w) grid as two frames of a video; "text" keeps
        consecutive text positions (positions.py). The square root of N must be an integer
        for "grid" (the map is H' = W').
    """

    cameras: tuple[str, ...] = CAMERA_CHANNELS
    image_max_pixels: int | None = None
    ego_status: bool = False
    chat_format: bool = True
    task_prompt: str = DEFAULT_TASK_PROMPT
    camera_labels: bool = True
    action_prompt: str = ""
    supervise_markers: bool = True
    bev_positions: str = "grid"

    def __post_init__(self) -> None:
        if self.bev_positions not in BEV_POSITIONS:
            raise ValueError(f"PromptConfig: bev_positions={self.bev_positions!r} must be one of {BEV_POSITIONS}")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        bad = [c for c in self.cameras if c not in CAMERA_CHANNELS]
        if bad:
            raise ValueError(f"PromptConfig: cameras={self.cameras} holds {bad}; choose from {CAMERA_CHANNELS}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"PromptConfig: cameras={self.cameras} repeats a channel")
        if self.image_max_pixels is not None and self.image_max_pixels < 1:
            raise ValueError(f"PromptConfig: {self.image_max_pixels=} must be >= 1 or None")
        if not self.task_prompt.strip():
            raise ValueError(f"PromptConfig: {self.task_prompt=} must not be empty")


class SequenceParseError(ValueError):
    """Ids that do not hold a `<scene> ... </scene> <world> N codes </world>` structure; one line."""


@dataclass
class EncodedSequence:
    """One sample's sequence (see the module docstring for the layout).

    input_ids / attention_mask / labels: (T,) long; labels -100 outside supervised positions.
    pixel_values: (P, C*tp*p*p) float32 and image_grid_thw: (I, 3) long, or None without images.
    scene_span: (start, end), end exclusive: positions of the scene text tokens (empty in a prefix).
    world_positions: (N,) long, input token = z(1)_n (empty in a prefix).
    action_positions: (A,) long, `<action>` and the action prompt (empty in a prefix).
    marker_positions: (M,) long, supervised marker tokens.
    prefix_len: tokens of the prompt, up to and including `<scene>`: the first generated position.
    command: the navigation command the prompt states (index into COMMANDS).
    """

    input_ids: torch.Tensor
    attention_mask: torch.Tensor
    labels: torch.Tensor
    pixel_values: torch.Tensor | None
    image_grid_thw: torch.Tensor | None
    scene_span: tuple[int, int]
    world_positions: torch.Tensor
    action_positions: torch.Tensor
    marker_positions: torch.Tensor
    prefix_len: int
    command: int

    @property
    def length(self) -> int:
        return int(self.input_ids.shape[0])

    @property
    def scene_positions(self) -> torch.Tensor:
        """(S,) long positions of the scene tokens."""
        return torch.arange(*self.scene_span, dtype=torch.long)

    @property
    def cond_positions(self) -> torch.Tensor:
        """(N + S + A,) positions whose hidden states form f_t: world, scene, action."""
        return torch.cat([self.world_positions, self.scene_positions, self.action_positions])


def command_name(command) -> str:
    """An index into COMMANDS or a command's name -> the name; ValueError otherwise."""
    ok = isinstance(command, (int, np.integer)) and not isinstance(command, bool) and 0 <= command < len(COMMANDS)
    name = COMMANDS[command] if ok else command
    if not isinstance(name, str) or name not in COMMAND_TEXT:
        raise ValueError(f"command={command!r} must be an index into {COMMANDS} or one of them")
    return name


def _flat_codes(codes, name: str) -> torch.Tensor:
    """(N,) or (H', W') integer codes (numpy or torch) -> (N,) long, raster order."""
    t = torch.as_tensor(np.asarray(codes) if not isinstance(codes, torch.Tensor) else codes)
    if t.is_floating_point() or t.dtype == torch.bool:
        raise ValueError(f"{name} must be integer codes, got dtype {t.dtype}")
    if t.dim() not in (1, 2):
        raise ValueError(f"{name} must be (N,) or (H', W') codes, got shape {tuple(t.shape)}")
    return t.reshape(-1).long().cpu()


def _to_pil(image) -> Image.Image:
    if isinstance(image, CameraImage):
        image = image.image
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image arrays must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
        return Image.fromarray(image)
    if isinstance(image, Image.Image):
        return image.convert("RGB")
    raise TypeError(f"images must be PIL images, (H, W, 3) uint8 arrays or CameraImage, got {type(image).__name__}")


def downscale(image: Image.Image, max_pixels: int | None) -> Image.Image:
    """`image` shrunk (aspect kept, bilinear) so that width * height <= max_pixels; unchanged if it fits."""
    w, h = image.size
    if max_pixels is None or w * h <= max_pixels:
        return image
    s = math.sqrt(max_pixels / (w * h))
    nw, nh = max(1, int(w * s)), max(1, int(h * s))
    return image.resize((nw, nh), Image.BILINEAR)


def kinematics_text(k: EgoKinematics) -> str:
    """The ego-status line of TPS-Drive*: velocity and acceleration (ego frame), yaw rate."""
    v, a = np.asarray(k.velocity, dtype=np.float64), np.asarray(k.acceleration, dtype=np.float64)
    return (f"Ego status: velocity ({v[0]:.2f}, {v[1]:.2f}) m/s, acceleration ({a[0]:.2f}, {a[1]:.2f}) m/s2, "
            f"yaw rate {float(k.yaw_rate):.3f} rad/s.")


def camera_label(channel: str) -> str:
    """'CAM_FRONT_LEFT' -> 'front left'."""
    return channel.removeprefix("CAM_").lower().replace("_", " ")


class SequenceBuilder:
    """Builds, batches and parses TPS-Drive sequences for one tokenizer / spatial vocabulary.

    tokenizer: the backbone's tokenizer (holding the spatial tokens).
    vocab: its SpatialVocab.
    processor: the VLMProcessor (needed only when cameras are used).
    num_cells: N, checked on every code sequence and parse when given.
    """

    def __init__(self, tokenizer, vocab: SpatialVocab, processor=None, config: PromptConfig | None = None,
                 num_cells: int | None = None, template: SceneTemplate | None = None) -> None:
        self.tokenizer = tokenizer
        self.vocab = vocab
        self.processor = processor
        self.config = config or PromptConfig()
        self.num_cells = num_cells
        self.template = template or SceneTemplate()
        if self.config.cameras and processor is None:
            raise ValueError(f"SequenceBuilder: cameras={self.config.cameras} need a processor")
        if num_cells is not None and num_cells < 1:
            raise ValueError(f"SequenceBuilder: {num_cells=} must be >= 1")
        self.pad_token_id = int(tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id)
        m = vocab.marker_id
        self.bev_open, self.bev_close = m(BEV_OPEN), m(BEV_CLOSE)
        self.scene_open, self.scene_close = m(SCENE_OPEN), m(SCENE_CLOSE)
        self.world_open, self.world_close = m(WORLD_OPEN), m(WORLD_CLOSE)
        self.action = m(ACTION)
        self._text_cache: dict[str, list[int]] = {}

    @classmethod
    def from_backbone(cls, backbone, config: PromptConfig | None = None, num_cells: int | None = None) -> SequenceBuilder:
        if backbone.vocab is None:
            raise ValueError("SequenceBuilder.from_backbone: the backbone has no spatial vocabulary (num_codes=0)")
        return cls(backbone.tokenizer, backbone.vocab, backbone.processor, config, num_cells)

    # -- pieces -----------------------------------------------------------------------------------

    def _text(self, text: str) -> list[int]:
        ids = self._text_cache.get(text)
        if ids is None:
            ids = list(self.tokenizer(text, add_special_tokens=False)[INPUT_IDS])
            self._text_cache[text] = ids
        return ids

    def _special(self, token: str) -> int:
        i = self.tokenizer.convert_tokens_to_ids(token)
        if i is None or i == self.tokenizer.unk_token_id:
            raise ValueError(f"tokenizer has no {token!r} (chat_format needs Qwen's chat tokens)")
        return int(i)

    def _code_ids(self, codes, name: str) -> list[int]:
        flat = _flat_codes(codes, name)
        if self.num_cells is not None and flat.numel() != self.num_cells:
            raise ValueError(f"{name} holds {flat.numel()} codes, expected N = {self.num_cells}")
        return self.vocab.codes_to_ids(flat).tolist()

    def _images(self, images) -> tuple[list[Image.Image], list[str]]:
        cams = self.config.cameras
        if not cams:
            return [], []
        if images is None:
            raise ValueError(f"PromptConfig.cameras={cams} but no images were given (cameras=() drops them)")
        if isinstance(images, Mapping):
            missing = [c for c in cams if c not in images]
            if missing:
                raise ValueError(f"images lack cameras {missing} of PromptConfig.cameras")
            chosen = [images[c] for c in cams]
        else:
            chosen = list(images)
            if len(chosen) != len(cams):
                raise ValueError(f"{len(chosen)} images given for the {len(cams)} cameras {cams}")
        return [downscale(_to_pil(im), self.config.image_max_pixels) for im in chosen], list(cams)

    def _prompt(self, images, current_codes, command, kinematics) -> tuple[list[int], dict[str, torch.Tensor]]:
        """Ids of the prompt up to and including `<scene>`, and the image tensors (or {})."""
        cfg = self.config
        ids: list[int] = []
        if cfg.chat_format:
            ids += [self._special(IM_START)] + self._text("user\n")
        ids += self._text(cfg.task_prompt + "\n")
        pil, cams = self._images(images)
        extra: dict[str, torch.Tensor] = {}
        if pil:
            proc = self.processor
            extra = proc.preprocess_images(pil)
            counts = proc.num_image_tokens(extra[IMAGE_GRID_THW])
            ids += self._text("Cameras:\n")
            for cam, n in zip(cams, counts):
                if cfg.camera_labels:
                    ids += self._text(f"{camera_label(cam)}: ")
                ids += [proc.vision_start_token_id] + [proc.image_token_id] * n + [proc.vision_end_token_id]
                ids += self._text("\n")
        ids += self._text("Bird's-eye view: ")
        ids += [self.bev_open] + self._code_ids(current_codes, "current_codes") + [self.bev_close]
        ids += self._text("\n")
        name = command_name(command)
        ids += self._text(f"Navigation command: {COMMAND_TEXT[name]}.\n")
        if cfg.ego_status:
            if kinematics is None:
                raise ValueError("PromptConfig.ego_status=True (TPS-Drive*) needs the ego kinematics")
            ids += self._text(kinematics_text(kinematics) + "\n")
        if cfg.chat_format:
            ids += [self._special(IM_END)] + self._text("\n") + [self._special(IM_START)] + self._text("assistant\n")
        ids.append(self.scene_open)
        return ids, extra

    def scene_text(self, scene: SceneStruct | str) -> str:
        """The canonical s_t text of a struct (a str is validated and canonicalised)."""
        struct = self.template.parse(scene) if isinstance(scene, str) else scene
        return self.template.render(struct)

    # -- building ---------------------------------------------------------------------------------

    def build(self, images, current_codes, command, kinematics: EgoKinematics | None, scene: SceneStruct | str,
              future_codes) -> EncodedSequence:
        """The training sequence of one sample.

        images: channel -> image mapping, or a sequence in PromptConfig.cameras order, or None
            (cameras=()); an image is PIL, (H, W, 3) uint8 or a CameraImage.
        current_codes / future_codes: (N,) or (H', W') primary codes of B_t / B_{t+dt}.
        command: index into COMMANDS or its name. kinematics: used only with ego_status.
        scene: s_t as a SceneStruct or template text.
        """
        ids, extra = self._prompt(images, current_codes, command, kinematics)
        prefix_len = len(ids)
        supervised: list[int] = []
        scene_ids = self._text(self.scene_text(scene))
        scene_span = (len(ids), len(ids) + len(scene_ids))
        ids += scene_ids
        supervised += range(*scene_span)
        markers: list[int] = []
        markers.append(len(ids))
        ids += [self.scene_close]
        markers.append(len(ids))
        ids += [self.world_open]
        world_ids = self._code_ids(future_codes, "future_codes")
        world = list(range(len(ids), len(ids) + len(world_ids)))
        ids += world_ids
        supervised += world
        markers.append(len(ids))
        ids += [self.world_close]
        action_start = len(ids)
        markers.append(len(ids))
        ids += [self.action]
        if self.config.action_prompt:
            ids += self._text(self.config.action_prompt)
        action = list(range(action_start, len(ids)))
        if self.config.supervise_markers:
            supervised += markers
        else:
            markers = []
        input_ids = torch.tensor(ids, dtype=torch.long)  # (T,)
        labels = torch.full_like(input_ids, IGNORE_INDEX)
        sup = torch.tensor(sorted(supervised), dtype=torch.long)
        labels[sup] = input_ids[sup]
        return EncodedSequence(
            input_ids=input_ids, attention_mask=torch.ones_like(input_ids), labels=labels,
            pixel_values=extra.get(PIXEL_VALUES), image_grid_thw=extra.get(IMAGE_GRID_THW), scene_span=scene_span,
            world_positions=torch.tensor(world, dtype=torch.long), action_positions=torch.tensor(action, dtype=torch.long),
            marker_positions=torch.tensor(markers, dtype=torch.long), prefix_len=prefix_len,
            command=COMMANDS.index(command_name(command)))

    def build_prefix(self, images, current_codes, command, kinematics: EgoKinematics | None = None) -> EncodedSequence:
        """The inference prompt: everything up to and including `<scene>` (= build(...)[:prefix_len])."""
        ids, extra = self._prompt(images, current_codes, command, kinematics)
        input_ids = torch.tensor(ids, dtype=torch.long)
        empty = torch.zeros(0, dtype=torch.long)
        return EncodedSequence(
            input_ids=input_ids, attention_mask=torch.ones_like(input_ids), labels=torch.full_like(input_ids, IGNORE_INDEX),
            pixel_values=extra.get(PIXEL_VALUES), image_grid_thw=extra.get(IMAGE_GRID_THW),
            scene_span=(len(ids), len(ids)), world_positions=empty, action_positions=empty.clone(),
            marker_positions=empty.clone(), prefix_len=len(ids), command=COMMANDS.index(command_name(command)))

    def build_from_sample(self, sample: Sample, current_codes, scene: SceneStruct | str, future_codes) -> EncodedSequence:
        """`build` with the cameras, command and kinematics of a reader Sample."""
        images = sample.cameras if self.config.cameras else None
        return self.build(images, current_codes, sample.command, sample.kinematics, scene, future_codes)

    def prefix_from_sample(self, sample: Sample, current_codes) -> EncodedSequence:
        images = sample.cameras if self.config.cameras else None
        return self.build_prefix(images, current_codes, sample.command, sample.kinematics)

    def count(self, num_cells: int, image_sizes: Sequence[tuple[int, int]] = (), scene: SceneStruct | str | None = None,
              ego_status: bool | None = None) -> dict[str, int]:
        """Exact token counts for N = num_cells and one image of (height, width) per camera in `image_sizes`.

        No pixels are processed (image token counts come from the processor's grid rule).
        Returns {"prompt" (up to and including <scene>), "images" (image tokens, labels and
        vision markers included), "scene", "world", "total"}; `scene` defaults to a fixed struct.
        """
        cfg = self.config
        if len(image_sizes) > len(cfg.cameras):
            raise ValueError(f"count: {len(image_sizes)} image sizes for the {len(cfg.cameras)} cameras {cfg.cameras}")
        if scene is None:
            scene = SceneStruct(**{k: v[0] for k, v in STRUCT_VALUES.items()})
        text_only = SequenceBuilder(self.tokenizer, self.vocab, self.processor,
                                    replace(cfg, cameras=(), ego_status=cfg.ego_status if ego_status is None else ego_status),
                                    None, self.template)
        zeros = torch.zeros(num_cells, dtype=torch.long)
        kin = EgoKinematics(np.zeros(2), np.zeros(2), 0.0, "can_bus")
        seq = text_only.build(None, zeros, 0, kin, scene, zeros)
        images = 0
        if image_sizes:
            images += len(self._text("Cameras:\n"))
            for cam, (h, w) in zip(cfg.cameras, image_sizes):
                label = len(self._text(f"{camera_label(cam)}: ")) if cfg.camera_labels else 0
                images += label + 2 + self.processor.tokens_for_size(h, w) + len(self._text("\n"))
        return {"prompt": seq.prefix_len + images, "images": images, "scene": seq.scene_span[1] - seq.scene_span[0],
                "world": num_cells, "total": seq.length + images}

    # -- batching ---------------------------------------------------------------------------------

    def collate(self, seqs: Sequence[EncodedSequence], padding_side: str = "right", **targets) -> dict[str, torch.Tensor]:
        """`collate(seqs, self.pad_token_id, ...)`."""
        return collate(seqs, self.pad_token_id, padding_side=padding_side, **targets)

    # -- parsing ----------------------------------------------------------------------------------

    def parse(self, ids) -> tuple[SceneStruct, torch.Tensor]:
        """Ids of a full sequence (or of a generated continuation starting at the scene text) -> (s_t, (N,) codes).

        The scene text lies between the first `<scene>` (or the start) and the next `</scene>`;
        the codes between the next `<world>` and `</world>`. Raises SequenceParseError (one line).
        """
        seq = [int(i) for i in (ids.reshape(-1).tolist() if hasattr(ids, "reshape") else ids)]
        start = seq.index(self.scene_open) + 1 if self.scene_open in seq else 0
        close = _find(seq, self.scene_close, start, "</scene>")
        text = self.tokenizer.decode(seq[start:close], skip_special_tokens=False, clean_up_tokenization_spaces=False)
        try:
            struct = self.template.parse(text)
        except ValueError as e:
            raise SequenceParseError(f"scene span: {e}") from None
        w_open = _find(seq, self.world_open, close + 1, "<world>")
        w_close = _find(seq, self.world_close, w_open + 1, "</world>")
        codes_ids = torch.tensor(seq[w_open + 1:w_close], dtype=torch.long)
        if not bool(self.vocab.is_bev(codes_ids).all()):
            bad = codes_ids[~self.vocab.is_bev(codes_ids)][:4].tolist()
            raise SequenceParseError(f"world span holds non-<bev_*> ids {bad}")
        if self.num_cells is not None and codes_ids.numel() != self.num_cells:
            raise SequenceParseError(f"world span holds {codes_ids.numel()} codes, expected N = {self.num_cells}")
        return struct, self.vocab.ids_to_codes(codes_ids)


def _find(seq: list[int], token: int, start: int, name: str) -> int:
    try:
        return seq.index(token, start)
    except ValueError:
        raise SequenceParseError(f"no {name} after position {start} (sequence of {len(seq)} ids)") from None


def _pad_index(rows: Sequence[torch.Tensor], offsets: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row position lists -> (B, W) shifted positions and (B, W) bool mask."""
    width = max((len(r) for r in rows), default=0)
    pos = torch.full((len(rows), width), PAD_POSITION, dtype=torch.long)
    mask = torch.zeros((len(rows), width), dtype=torch.bool)
    for i, (r, off) in enumerate(zip(rows, offsets)):
        pos[i, :len(r)] = r + off
        mask[i, :len(r)] = True
    return pos, mask


def collate(seqs: Sequence[EncodedSequence], pad_token_id: int, padding_side: str = "right",
            residual_codes: torch.Tensor | None = None, trajectory: torch.Tensor | None = None,
            trajectory_valid: torch.Tensor | None = None, ego_status: torch.Tensor | None = None,
            current_residual_codes: torch.Tensor | None = None,
            current_motion: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Pad a batch (see the module docstring for the keys and shapes); nothing is shifted.

    residual_codes: (B, L-1, N) long targets of the residual heads; trajectory: (B, T, 3)
    ego-frame poses; trajectory_valid: (B, T) bool; ego_status: (B, 5) kinematics;
    current_residual_codes: (B, L-1, N) long; current_motion: (B, n_motion) float. Each is added under its key when
    given.
    """
    if not seqs:
        raise ValueError("collate: empty batch")
    if padding_side not in PADDING_SIDES:
        raise ValueError(f"collate: {padding_side=} must be one of {PADDING_SIDES}")
    b = len(seqs)
    t = max(s.length for s in seqs)
    offsets = [t - s.length if padding_side == "left" else 0 for s in seqs]
    input_ids = torch.full((b, t), pad_token_id, dtype=torch.long)  # (B, T)
    attention_mask = torch.zeros((b, t), dtype=torch.long)  # (B, T)
    labels = torch.full((b, t), IGNORE_INDEX, dtype=torch.long)  # (B, T)
    for i, (s, off) in enumerate(zip(seqs, offsets)):
        input_ids[i, off:off + s.length] = s.input_ids
        attention_mask[i, off:off + s.length] = s.attention_mask
        labels[i, off:off + s.length] = s.labels
    n_world = {int(s.world_positions.numel()) for s in seqs}
    if len(n_world) != 1:
        raise ValueError(f"collate: samples hold different numbers of world codes {sorted(n_world)}")
    world = torch.stack([s.world_positions + off for s, off in zip(seqs, offsets)])  # (B, N)
    scene_pos, scene_mask = _pad_index([s.scene_positions for s in seqs], offsets)  # (B, S)
    action_pos, action_mask = _pad_index([s.action_positions for s in seqs], offsets)  # (B, A)
    marker_pos, marker_mask = _pad_index([s.marker_positions for s in seqs], offsets)  # (B, M)
    cond_pos, cond_mask = _pad_index([s.cond_positions for s in seqs], offsets)  # (B, N + S + A)
    batch = {
        INPUT_IDS: input_ids, ATTENTION_MASK: attention_mask, LABELS: labels,
        PREFIX_LEN: torch.tensor([s.prefix_len + off for s, off in zip(seqs, offsets)], dtype=torch.long),
        WORLD_POSITIONS: world, SCENE_POSITIONS: scene_pos, SCENE_MASK: scene_mask,
        ACTION_POSITIONS: action_pos, ACTION_MASK: action_mask, MARKER_POSITIONS: marker_pos, MARKER_MASK: marker_mask,
        COND_POSITIONS: cond_pos, COND_MASK: cond_mask,
        COMMAND: torch.tensor([s.command for s in seqs], dtype=torch.long),
    }
    with_images = [s for s in seqs if s.pixel_values is not None]
    if with_images:
        batch[PIXEL_VALUES] = torch.cat([s.pixel_values for s in with_images])  # (P, F)
        batch[IMAGE_GRID_THW] = torch.cat([s.image_grid_thw for s in with_images])  # (I, 3)
    n = next(iter(n_world))
    if residual_codes is not None:
        residual_codes = torch.as_tensor(residual_codes).long()
        if residual_codes.dim() != 3 or residual_codes.shape[0] != b or residual_codes.shape[2] != n:
            raise ValueError(f"collate: residual_codes must be ({b}, L-1, {n}), got {tuple(residual_codes.shape)}")
        batch[RESIDUAL_CODES] = residual_codes
    if current_residual_codes is not None:
        current_residual_codes = torch.as_tensor(current_residual_codes).long()
        # (a prefix batch holds no world codes: N is then the current map's, not checked here)
        if (current_residual_codes.dim() != 3 or current_residual_codes.shape[0] != b
                or (n and current_residual_codes.shape[2] != n)):
            raise ValueError(f"collate: current_residual_codes must be ({b}, L-1, {n or 'N'}), got "
                             f"{tuple(current_residual_codes.shape)}")
        batch[CURRENT_RESIDUAL_CODES] = current_residual_codes
    if current_motion is not None:
        current_motion = torch.as_tensor(current_motion).float()
        if current_motion.dim() != 2 or current_motion.shape[0] != b:
            raise ValueError(f"collate: current_motion must be ({b}, n_motion), got {tuple(current_motion.shape)}")
        batch[CURRENT_MOTION] = current_motion
    if trajectory is not None:
        trajectory = torch.as_tensor(trajectory).float()
        if trajectory.dim() != 3 or trajectory.shape[0] != b or trajectory.shape[2] != 3:
            raise ValueError(f"collate: trajectory must be ({b}, T, 3), got {tuple(trajectory.shape)}")
        batch[TRAJECTORY] = trajectory
    if trajectory_valid is not None:
        trajectory_valid = torch.as_tensor(trajectory_valid).bool()
        if trajectory is None or tuple(trajectory_valid.shape) != tuple(trajectory.shape[:2]):
            raise ValueError(f"collate: trajectory_valid must be (B, T) beside a trajectory, got "
                             f"{tuple(trajectory_valid.shape)}")
        batch[TRAJECTORY_VALID] = trajectory_valid
    if ego_status is not None:
        ego_status = torch.as_tensor(ego_status).float()
        if ego_status.dim() != 2 or ego_status.shape[0] != b:
            raise ValueError(f"collate: ego_status must be ({b}, 5), got {tuple(ego_status.shape)}")
        batch[EGO_STATUS] = ego_status
    return batch
