"""Stage-2 (SFT) training samples: precomputed supervision, cached on disk, served as TPS-Drive sequences.

    samples = load_or_encode(reader, tokenizer, cache_dir, key)   # encodes once, then reads the cache
    data = SFTDataset(samples, model.builder, image_reader=None)   # a torch Dataset
    batch = data.collate([data[i] for i in idx])                   # prompt.py's batch keys + INDEX

One sample per keyframe t of the split that has a keyframe Δt later (`Targets.future_token`):

    current_codes     (M, H', W') long     primary codes z(1)_t of B_t (the prompt's purified BEV)
    current_residual_codes (M, L-1, H', W') long  residual levels of B_t (the residual persistence
                                           prior's input; not in the prompt)
    current_motion    (M, n) float32       B_t's ego-motion planes' values (data/bev.py ego_motion_values; n = 0
                                           without them): the motion inputs (vlm/motion_inputs.py)
    future_codes      (M, L, H', W') long  all L levels of B_{t+Δt} (ego frame at t+Δt): level 0 is
                                           the <world> span, levels 1..L-1 the residual heads' targets
    scene_texts       M strings            s_t (RuleLabeler, or given labels), canonical template text
    command           (M,) long            index into COMMANDS
    kinematics        (M, 5) float32       vx, vy (m/s), ax, ay (m/s^2), yaw rate (rad/s); ego frame at t
    kinematics_source M strings            'can_bus' | 'ego_pose'
    trajectory        (M, 8, 3) float32    GT (x, y, heading) at 0.5 s steps, ego frame at t
    trajectory_valid  (M, 8) bool
    reader_index      (M,) long            the keyframe's index in the reader (its cameras, when used)
    tokens            M strings            sample tokens

Codes come from the FROZEN Stage-1 tokenizer (eval mode, every keyframe's BEV encoded once).
The cache is one safetensors file per (tokenizer weights, data, labeler) key: a re-run or a
resumed run reads it instead of rendering and encoding again. Images are not cached: with
cameras in the prompt, `SFTDataset` reads them from the reader per item.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..fileio import read_safetensors, safetensors_metadata, write_safetensors
from ..keys import CURRENT_MOTION, CURRENT_RESIDUAL_CODES, INDEX, RESIDUAL_CODES, SEQUENCE, TRAJECTORY, TRAJECTORY_VALID
from ..types import EgoKinematics

FORMAT = "tpsdrive.sft_samples/3"  # /2: + current_residual_codes; /3: + current_motion
_ARRAYS = ("current_codes", "current_residual_codes", "current_motion", "future_codes", "command", "kinematics",
           "trajectory", "trajectory_valid", "reader_index")
_STRINGS = ("tokens", "scene_texts", "kinematics_source")


@dataclass
class SFTSamples:
    """The precomputed supervision of one split (module docstring for the fields and shapes)."""

    tokens: list[str]
    current_codes: np.ndarray
    current_residual_codes: np.ndarray
    current_motion: np.ndarray
    future_codes: np.ndarray
    scene_texts: list[str]
    command: np.ndarray
    kinematics: np.ndarray
    kinematics_source: list[str]
    trajectory: np.ndarray
    trajectory_valid: np.ndarray
    reader_index: np.ndarray

    def __post_init__(self) -> None:
        m = len(self.tokens)
        if self.current_codes.ndim != 3 or self.future_codes.ndim != 4:
            raise ValueError(f"SFTSamples: codes must be (M, H', W') and (M, L, H', W'), got "
                             f"{self.current_codes.shape} and {self.future_codes.shape}")
        want = (self.future_codes.shape[0], self.future_codes.shape[1] - 1, *self.future_codes.shape[2:])
        if tuple(self.current_residual_codes.shape) != want:
            raise ValueError(f"SFTSamples: current_residual_codes must be {want} like the future's residual levels, "
                             f"got {tuple(self.current_residual_codes.shape)}")
        if self.current_motion.ndim != 2:
            raise ValueError(f"SFTSamples: current_motion must be (M, n_motion), got {self.current_motion.shape}")
        shapes = {"current_codes": self.current_codes.shape[0], "future_codes": self.future_codes.shape[0],
                  CURRENT_MOTION: self.current_motion.shape[0],
                  "scene_texts": len(self.scene_texts), "command": len(self.command),
                  "kinematics": len(self.kinematics), "kinematics_source": len(self.kinematics_source),
                  "trajectory": len(self.trajectory), "trajectory_valid": len(self.trajectory_valid),
                  "reader_index": len(self.reader_index)}
        bad = {k: v for k, v in shapes.items() if v != m}
        if bad:
            raise ValueError(f"SFTSamples: {m} tokens but {bad}")

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def num_levels(self) -> int:
        return int(self.future_codes.shape[1])

    def subset(self, indices: Sequence[int]) -> SFTSamples:
        idx = np.asarray(indices, dtype=np.int64)
        return SFTSamples(**{k: getattr(self, k)[idx] for k in _ARRAYS},
                          **{k: [getattr(self, k)[i] for i in idx] for k in _STRINGS})

    def kinematics_of(self, i: int) -> EgoKinematics:
        k = self.kinematics[i].astype(np.float64)
        return EgoKinematics(k[0:2].copy(), k[2:4].copy(), float(k[4]), self.kinematics_source[i])

    # -- cache ------------------------------------------------------------------------------------

    def save(self, path: str | Path, key: str) -> Path:
        """One safetensors file (arrays; the strings and the key as JSON metadata), written atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format": FORMAT, "key": key, **{k: json.dumps(getattr(self, k)) for k in _STRINGS}}
        tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
        write_safetensors({k: np.ascontiguousarray(getattr(self, k)) for k in _ARRAYS}, str(tmp), metadata=meta)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path, key: str | None = None) -> SFTSamples:
        """Read a cache file; ValueError if it is not one, or was made for another key."""
        meta = safetensors_metadata(path)
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        if key is not None and meta.get("key") != key:
            raise ValueError(f"{path}: made for cache key {meta.get('key')!r}, expected {key!r}")
        arrays = read_safetensors(path, framework="numpy")
        return cls(**{k: arrays[k] for k in _ARRAYS}, **{k: json.loads(meta[k]) for k in _STRINGS})


def cache_key(parts: Mapping) -> str:
    """SHA-256 of a JSON-serialisable description of everything the samples depend on."""
    return hashlib.sha256(json.dumps({"format": FORMAT, **parts}, sort_keys=True).encode()).hexdigest()


@torch.no_grad()
def encode_split(reader, tokenizer, labeler=None, labels: Mapping[str, object] | None = None,
                 batch_size: int = 16, progress: bool = False) -> SFTSamples:
    """Render, encode and label every keyframe of `reader` (a NuScenesReader with a BEV source).

    tokenizer: the frozen AgentCentricTokenizer (run in eval mode; its state is not changed).
    labeler: a RuleLabeler (default one when None) giving s_t; `labels` (token -> SceneStruct or
        template text, e.g. reviewed VLM labels) takes precedence where it has the token.
    """
    from .bev import ego_motion_channels, ego_motion_values
    from .scene.rules import LabelInputs, RuleLabeler, scene_description

    labeler = labeler or RuleLabeler()
    was_training = tokenizer.training
    tokenizer.eval()
    device = next(tokenizer.parameters()).device
    n = len(reader)
    motion_channels = ego_motion_channels(tuple(getattr(reader.bev_source, "channel_names", ())))
    # codes[key] (L, H', W'): key = reader index i of a keyframe, or ("future", i) for the future frame of keyframe
    # i when that frame is not a keyframe of the reader (NavsimReader.future_bev: navsim's scenes are sparse)
    codes: dict = {}
    rows: list[dict] = []
    pending: list[tuple[object, np.ndarray]] = []

    def flush() -> None:
        bev = torch.from_numpy(np.stack([b for _, b in pending])).to(device)  # (b, C, H, W)
        z = tokenizer.encode(bev, levels=tokenizer.default_levels).cpu().numpy()  # (b, L, H', W'), the trained levels
        for (key, _), zi in zip(pending, z):
            codes[key] = zi
        pending.clear()

    def encode(key, bev: np.ndarray) -> None:
        pending.append((key, bev))
        if len(pending) == batch_size:
            flush()

    items = range(n)
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="SFT samples (encode + label)", leave=False)
    for i in items:
        sample, targets = reader[i]
        if sample.bev is None:
            raise ValueError("encode_split needs a reader with a bev_source")
        encode(i, sample.bev)
        if targets.future_token is None:
            continue
        future = _future_index(reader, targets.future_token)
        if future is None:
            future = ("future", i)
            encode(future, reader.future_bev(i))
        text = labels.get(sample.token) if labels is not None else None
        if text is None:
            text = labeler.label_text(LabelInputs.at(sample, targets, scene_description(reader, sample)))
        elif not isinstance(text, str):
            text = labeler.template.render(text)
        k = sample.kinematics
        rows.append({"i": i, "future": future, "token": sample.token, "text": text,
                     "motion": ego_motion_values(sample.bev, motion_channels),
                     "command": sample.command,
                     "kin": [*np.asarray(k.velocity, float), *np.asarray(k.acceleration, float), float(k.yaw_rate)],
                     "source": k.source, "traj": targets.trajectory.poses, "valid": targets.trajectory.valid})
    if pending:
        flush()
    tokenizer.train(was_training)
    if not rows:
        raise ValueError(f"no keyframe of split {getattr(reader, 'split', None)!r} has a keyframe "
                         f"{getattr(reader, 'delta_keyframes', '?')} later")
    return SFTSamples(
        tokens=[r["token"] for r in rows],
        current_codes=np.stack([codes[r["i"]][0] for r in rows]).astype(np.int64),
        current_residual_codes=np.stack([codes[r["i"]][1:] for r in rows]).astype(np.int64),
        current_motion=np.stack([r["motion"] for r in rows]).astype(np.float32),
        future_codes=np.stack([codes[r["future"]] for r in rows]).astype(np.int64),
        scene_texts=[r["text"] for r in rows],
        command=np.array([r["command"] for r in rows], dtype=np.int64),
        kinematics=np.array([r["kin"] for r in rows], dtype=np.float32),
        kinematics_source=[r["source"] for r in rows],
        trajectory=np.stack([r["traj"] for r in rows]).astype(np.float32),
        trajectory_valid=np.stack([r["valid"] for r in rows]).astype(bool),
        reader_index=np.array([r["i"] for r in rows], dtype=np.int64),
    )


def _future_index(reader, token: str) -> int | None:
    """Reader index of a future frame's token; None when it is no keyframe of the reader and the reader renders
    future frames itself (`future_bev`); a KeyError otherwise."""
    try:
        return reader.index_of(token)
    except KeyError:
        if hasattr(reader, "future_bev"):
            return None
        raise


def load_or_encode(reader, tokenizer, cache_dir: str | Path, key_parts: Mapping, labeler=None,
                   labels: Mapping[str, object] | None = None, batch_size: int = 16,
                   progress: bool = False) -> tuple[SFTSamples, Path]:
    """`encode_split`, cached in `<cache_dir>/<split>-<key>.safetensors`; returns (samples, cache file).

    key_parts: what the samples depend on beyond the reader's split and tokens (the caller's
    tokenizer hash, BEV and data config, labeler config); hashed into the file name.
    """
    parts = {**key_parts, "split": getattr(reader, "split", None),
             "tokens": hashlib.sha256("\n".join(reader.sample_tokens).encode()).hexdigest()}
    if labels is not None:
        parts["labels"] = hashlib.sha256(json.dumps({k: str(v) for k, v in sorted(labels.items())}).encode()).hexdigest()
    key = cache_key(parts)
    path = Path(cache_dir) / f"{parts['split'] or 'all'}-{key[:16]}.safetensors"
    if path.is_file():
        try:
            return SFTSamples.load(path, key), path
        except ValueError:
            pass  # another format or key: encode again and overwrite
    samples = encode_split(reader, tokenizer, labeler, labels, batch_size, progress)
    return samples, samples.save(path, key)


class SFTDataset(torch.utils.data.Dataset):
    """SFTSamples as TPS-Drive training sequences (vlm/prompt.py) with their residual and trajectory targets.

    builder: the model's SequenceBuilder (its PromptConfig decides cameras and ego status).
    image_reader: the reader the samples came from; needed only when the prompt has cameras.
    Item i -> {SEQUENCE: EncodedSequence, RESIDUAL_CODES: (L-1, N) long, CURRENT_RESIDUAL_CODES: (L-1, N) long,
    TRAJECTORY: (8, 3), TRAJECTORY_VALID: (8,), INDEX: i}.
    """

    def __init__(self, samples: SFTSamples, builder, image_reader=None) -> None:
        if builder.config.cameras and image_reader is None:
            raise ValueError(f"SFTDataset: the prompt's cameras {builder.config.cameras} need the image_reader")
        self.samples, self.builder, self.image_reader = samples, builder, image_reader

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict:
        s = self.samples
        current, future = s.current_codes[i], s.future_codes[i]  # (H', W'), (L, H', W')
        if self.builder.config.cameras:
            sample, _ = self.image_reader[int(s.reader_index[i])]
            seq = self.builder.build_from_sample(sample, current, s.scene_texts[i], future[0])
        else:
            seq = self.builder.build(None, current, int(s.command[i]), s.kinematics_of(i), s.scene_texts[i], future[0])
        # (L-1, N): empty (0, N) for a one-level (primary-phase) tokenizer
        levels, cells = future.shape[0] - 1, future[0].size
        return {SEQUENCE: seq, RESIDUAL_CODES: torch.from_numpy(future[1:].reshape(levels, cells)),
                CURRENT_RESIDUAL_CODES: torch.from_numpy(s.current_residual_codes[i].reshape(levels, cells)),
                CURRENT_MOTION: torch.from_numpy(s.current_motion[i]),
                TRAJECTORY: torch.from_numpy(s.trajectory[i]),
                TRAJECTORY_VALID: torch.from_numpy(s.trajectory_valid[i]), INDEX: i}

    def prefix(self, i: int):
        """The inference prompt of sample i (everything up to `<scene>`): what `TPSDrive.plan` decodes from."""
        s = self.samples
        if self.builder.config.cameras:
            sample, _ = self.image_reader[int(s.reader_index[i])]
            return self.builder.prefix_from_sample(sample, s.current_codes[i])
        return self.builder.build_prefix(None, s.current_codes[i], int(s.command[i]), s.kinematics_of(i))

    def collate(self, items: list[dict]) -> dict:
        """prompt.py's batch (RESIDUAL_CODES, TRAJECTORY, TRAJECTORY_VALID, EGO_STATUS included) + INDEX (B,) long."""
        batch = self.builder.collate([it[SEQUENCE] for it in items],
                                     residual_codes=torch.stack([it[RESIDUAL_CODES] for it in items]),
                                     current_residual_codes=torch.stack([it[CURRENT_RESIDUAL_CODES] for it in items]),
                                     current_motion=torch.stack([it[CURRENT_MOTION] for it in items]),
                                     trajectory=torch.stack([it[TRAJECTORY] for it in items]),
                                     trajectory_valid=torch.stack([it[TRAJECTORY_VALID] for it in items]),
                                     ego_status=torch.from_numpy(self.samples.kinematics[[it[INDEX] for it in items]]))
        batch[INDEX] = torch.tensor([it[INDEX] for it in items], dtype=torch.long)
        return batch
