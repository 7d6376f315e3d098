"""Text + image inputs of the backbone, without transformers' AutoProcessor.

    proc = VLMProcessor(tokenizer, image_processor)
    batch = proc(["<|vision_start|><|image_pad|><|vision_end|> Describe the scene."], images=[img])
        input_ids          (B, T) long   each <|image_pad|> expanded to the image's token count
        attention_mask     (B, T) long   1 = token, 0 = padding
        mm_token_type_ids  (B, T) int    0 text, 1 image, 2 video (M-RoPE needs it)
        pixel_values       (sum_i t_i*h_i*w_i, C * temporal_patch * patch^2) float32, flattened patches
        image_grid_thw     (N_images, 3) long, (t, h, w) in patches per image

The Qwen AutoProcessors (Qwen3VLProcessor for Qwen3.5 / Qwen3-VL, Qwen2_5_VLProcessor) bundle a
video processor that needs torchvision, which does not install beside the pinned CPU torch
wheel. This class does the same image path with the PIL image processor
(`Qwen2VLImageProcessorPil`, which all three families use) and the tokenizer; where torchvision
is importable and a checkpoint is on disk, `load_processor` wraps the checkpoint's
AutoProcessor instead and this class delegates to it.

An image occupies t*h*w / m^2 LM tokens, (t, h, w) its patch grid and m the spatial merge size.
Images are consumed in order: the k-th `<|image_pad|>` of the batch (texts in order) is the
k-th image. The sequence around them (chat template or not) is the caller's.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..keys import ATTENTION_MASK, IMAGE_GRID_THW, INPUT_IDS, PIXEL_VALUES
from .tiny_tokenizer import IMAGE_PAD, VIDEO_PAD, VISION_END, VISION_START

IMAGE_PLACEHOLDER = VISION_START + IMAGE_PAD + VISION_END  # one image, before expansion

MM_TEXT, MM_IMAGE, MM_VIDEO = 0, 1, 2


def torchvision_available() -> bool:
    return importlib.util.find_spec("torchvision") is not None


class VLMProcessor:
    """Tokenizer + image processor; see the module docstring for the batch it returns."""

    def __init__(self, tokenizer, image_processor, hf_processor=None) -> None:
        self.tokenizer = tokenizer
        self.image_processor = image_processor
        self.hf_processor = hf_processor  # transformers' AutoProcessor, when usable
        self.image_token_id = self._id(IMAGE_PAD)
        self.video_token_id = self._id(VIDEO_PAD)
        self.vision_start_token_id = self._id(VISION_START)
        self.vision_end_token_id = self._id(VISION_END)

    def _id(self, token: str) -> int:
        i = self.tokenizer.convert_tokens_to_ids(token)
        if i is None or i == self.tokenizer.unk_token_id:
            raise ValueError(f"tokenizer has no {token!r} token (not a Qwen-VL tokenizer?)")
        return int(i)

    @property
    def merge_size(self) -> int:
        return int(self.image_processor.merge_size)

    @property
    def patch_size(self) -> int:
        return int(self.image_processor.patch_size)

    # -- images -------------------------------------------------------------------------------

    def preprocess_images(self, images: Sequence) -> dict[str, torch.Tensor]:
        """PIL images or (H, W, 3) uint8 arrays -> pixel_values (P, C*tp*p*p), image_grid_thw (N, 3)."""
        out = self.image_processor(images=list(images), return_tensors="pt")
        return {PIXEL_VALUES: out[PIXEL_VALUES], IMAGE_GRID_THW: out[IMAGE_GRID_THW].long()}

    def num_image_tokens(self, image_grid_thw: torch.Tensor | np.ndarray) -> list[int]:
        """LM tokens per image: t*h*w // merge_size^2, for each row (t, h, w) of image_grid_thw (N, 3)."""
        grid = np.asarray(image_grid_thw, dtype=np.int64).reshape(-1, 3)
        return [int(n) for n in grid.prod(axis=1) // self.merge_size ** 2]

    def tokens_for_size(self, height: int, width: int) -> int:
        """LM tokens an image of height x width pixels will take (no pixels needed)."""
        n_patches = self.image_processor.get_number_of_image_patches(height, width, {})
        return n_patches // self.merge_size ** 2

    # -- text ---------------------------------------------------------------------------------

    def expand_image_placeholders(self, texts: Sequence[str], counts: Sequence[int]) -> list[str]:
        """Replace the k-th `<|image_pad|>` (over all texts in order) by counts[k] copies of it."""
        total = sum(t.count(IMAGE_PAD) for t in texts)
        if total != len(counts):
            raise ValueError(f"{total} {IMAGE_PAD} placeholders in the text but {len(counts)} images")
        it = iter(counts)
        out = []
        for t in texts:
            pieces = t.split(IMAGE_PAD)
            out.append(pieces[0] + "".join(IMAGE_PAD * next(it) + p for p in pieces[1:]))
        return out

    def mm_token_type_ids(self, input_ids: torch.Tensor) -> torch.Tensor:
        """(B, T) token types for M-RoPE: 1 at image tokens, 2 at video tokens, 0 elsewhere."""
        types = torch.zeros_like(input_ids, dtype=torch.int32)
        types[input_ids == self.image_token_id] = MM_IMAGE
        types[input_ids == self.video_token_id] = MM_VIDEO
        return types

    def __call__(self, text: str | Sequence[str], images: Sequence | None = None, padding: bool = True,
                 padding_side: str = "right") -> dict[str, torch.Tensor]:
        """Tokenise `text` (one string or a batch) with `images` (flat list, in placeholder order)."""
        texts = [text] if isinstance(text, str) else list(text)
        images = list(images) if images is not None else []
        if self.hf_processor is not None:
            out = self.hf_processor(text=texts, images=images or None, padding=padding, padding_side=padding_side,
                                    return_tensors="pt")
            out = dict(out)
            out.setdefault("mm_token_type_ids", self.mm_token_type_ids(out[INPUT_IDS]))
            return out
        batch: dict[str, torch.Tensor] = {}
        counts: list[int] = []
        if images:
            batch.update(self.preprocess_images(images))
            counts = self.num_image_tokens(batch[IMAGE_GRID_THW])
        texts = self.expand_image_placeholders(texts, counts)
        enc = self.tokenizer(texts, padding=padding, padding_side=padding_side, return_tensors="pt",
                             add_special_tokens=False)
        batch[INPUT_IDS] = enc[INPUT_IDS]
        batch[ATTENTION_MASK] = enc[ATTENTION_MASK]
        batch["mm_token_type_ids"] = self.mm_token_type_ids(enc[INPUT_IDS])
        return batch

    def save_pretrained(self, directory: str | Path) -> None:
        directory = Path(directory)
        self.tokenizer.save_pretrained(str(directory))
        self.image_processor.save_pretrained(str(directory))


def tiny_image_processor(patch_size: int, temporal_patch_size: int, merge_size: int, min_pixels: int,
                         max_pixels: int):
    """The PIL Qwen2-VL image processor sized for a tiny vision tower (mean = std = 0.5, as Qwen3.5's)."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )

    return Qwen2VLImageProcessorPil(patch_size=patch_size, temporal_patch_size=temporal_patch_size,
                                    merge_size=merge_size, size={"shortest_edge": min_pixels, "longest_edge": max_pixels},
                                    image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5])


def load_processor(path: str | Path, tokenizer=None, min_pixels: int | None = None,
                   max_pixels: int | None = None) -> VLMProcessor:
    """The processor of a checkpoint directory (local files only).

    AutoProcessor where torchvision is importable (its fast image processor and video
    processor), else the checkpoint's PIL image processor + tokenizer. `tokenizer` replaces the
    checkpoint's (e.g. one with the spatial tokens added); min/max_pixels override the area bounds.
    """
    from transformers import AutoImageProcessor, AutoTokenizer

    path = str(path)
    bounds = {k: v for k, v in (("min_pixels", min_pixels), ("max_pixels", max_pixels)) if v is not None}
    if tokenizer is None:
        tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    backend = "torchvision" if torchvision_available() else "pil"
    image_processor = AutoImageProcessor.from_pretrained(path, local_files_only=True, backend=backend, **bounds)
    hf = None
    if backend == "torchvision":
        from transformers import AutoProcessor

        hf = AutoProcessor.from_pretrained(path, local_files_only=True)
        hf.tokenizer = tokenizer
        hf.image_processor = image_processor
    return VLMProcessor(tokenizer, image_processor, hf_processor=hf)
