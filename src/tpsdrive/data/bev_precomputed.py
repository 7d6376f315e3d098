"""Precomputed BEV maps: a directory of per-keyframe (C, H, W) features keyed by sample token.

The `precomputed` BEV source (``bev.source: precomputed``, ``bev.features_dir: DIR``) reads what a user's
own perception model exported (e.g. BEVFormer's 256 x 200 x 200 BEV of each sample), and
`tpsdrive bev export` writes the same format from this project's sources, so the path is exercised end to
end. Everything else of a sample (boxes, trajectory, map, kinematics) is still read from the dataroot.

Layout of DIR::

    manifest.json           {"format": "tpsdrive.bev_features/1", "shape": [C, H, W], "dtype": "float32",
                             "channels": [C names], "grid": {"x_extent_m", "y_extent_m", "resolution_m"},
                             "frame": FRAME, "source": "<what produced the maps>", "tokens": [sample tokens]}
    <sample token>.safetensors   one float32 tensor "features" of shape [C, H, W]

The maps are in the ego frame at t with the grid convention of `data/bev.py` (row 0 the front edge, col 0
the left edge) and hold data up to t only (the exporter's duty: a temporal source aligns the PAST into t).
The manifest is the completeness marker: it is written last (atomically) and lists the tokens whose files
are complete, so a killed export leaves either the previous manifest or none, never a manifest that names a
missing map. Exporting another split into the same DIR adds its tokens (shape, channels, grid and the source
description, which names the raster's seed and settings or the encoder's weights hash, must agree).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..fileio import FileFormatError, atomic_json, read_json, read_safetensors, write_safetensors
from .bev import BEVGridConfig, KeyedBEVSource

FORMAT = "tpsdrive.bev_features/1"
MANIFEST = "manifest.json"
FEATURES = "features"  # the tensor's name in each <token>.safetensors
FRAME = "ego frame at t: x forward, y left (m); row 0 = front edge (x = +x_extent), col 0 = left edge (y = +y_extent)"


@dataclass(frozen=True)
class BEVManifest:
    """What a features directory holds (module docstring). shape: (C, H, W); tokens: the complete maps."""

    shape: tuple[int, int, int]
    channels: tuple[str, ...]
    grid: BEVGridConfig
    source: str
    tokens: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ValueError(f"BEVManifest: shape {self.shape} must be (C, H, W), each >= 1")
        if len(self.channels) != self.shape[0]:
            raise ValueError(f"BEVManifest: {len(self.channels)} channel names for C = {self.shape[0]}")
        if (self.grid.height, self.grid.width) != tuple(self.shape[1:]):
            raise ValueError(f"BEVManifest: grid {self.grid} is {self.grid.height} x {self.grid.width} cells, "
                             f"the maps are {self.shape[1]} x {self.shape[2]}")

    def to_json(self) -> dict:
        g = self.grid
        return {"format": FORMAT, "shape": list(self.shape), "dtype": "float32", "channels": list(self.channels),
                "grid": {"x_extent_m": g.x_extent_m, "y_extent_m": g.y_extent_m, "resolution_m": g.resolution_m},
                "frame": FRAME, "source": self.source, "tokens": list(self.tokens)}

    @classmethod
    def read(cls, directory: str | Path) -> BEVManifest:
        """The manifest of ``directory``; one-line errors naming the file for a missing, foreign or bad one."""
        path = Path(directory) / MANIFEST
        if Path(directory).is_dir() and not path.is_file():
            raise FileNotFoundError(f"{path}: no manifest: not a precomputed BEV directory, or its export did not "
                                    "finish (`tpsdrive bev export` writes the manifest last)")
        d = read_json(path, dict)
        if d.get("format") != FORMAT:
            raise FileFormatError(f"{path}: format {d.get('format')!r}, expected {FORMAT!r}")
        if d.get("dtype", "float32") != "float32":
            raise FileFormatError(f"{path}: dtype {d.get('dtype')!r}, expected 'float32'")
        try:
            grid = BEVGridConfig(**{k: float(d["grid"][k]) for k in ("x_extent_m", "y_extent_m", "resolution_m")})
            return cls(shape=tuple(int(v) for v in d["shape"]), channels=tuple(str(c) for c in d["channels"]),
                       grid=grid, source=str(d.get("source", "")), tokens=tuple(str(t) for t in d["tokens"]))
        except (KeyError, TypeError, ValueError) as e:
            raise FileFormatError(f"{path}: not a {FORMAT} manifest ({type(e).__name__}: {e})") from None


def feature_path(directory: str | Path, token: str) -> Path:
    if not token or "/" in token or os.sep in token or token.startswith("."):
        raise ValueError(f"sample token {token!r} cannot name a file")
    return Path(directory) / f"{token}.safetensors"


class PrecomputedBEVSource(KeyedBEVSource):
    """B_t read from a features directory (module docstring) by sample token.

    directory: the features directory. grid: the config's BEV grid; the manifest's must equal it (the
    detector's boxes, the metrics and the planner's frames are laid out on it).
    """

    def __init__(self, directory: str | Path, grid: BEVGridConfig) -> None:
        self.directory = Path(directory)
        self.manifest = BEVManifest.read(self.directory)
        if self.manifest.grid != grid:
            raise ValueError(f"{self.directory / MANIFEST}: the maps' grid {self.manifest.grid} differs from the "
                             f"config's bev.grid {grid}; set bev.grid to the export's")
        self._tokens = frozenset(self.manifest.tokens)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self.manifest.channels

    @property
    def identity(self) -> str:
        """What the maps are: the manifest's source (the reader's dataset_id records it)."""
        return f"precomputed: {self.manifest.source}"

    def load(self, token: str) -> np.ndarray:
        path = feature_path(self.directory, token)
        if token not in self._tokens:
            raise KeyError(f"{self.directory}: no precomputed BEV for sample token {token!r} (the manifest lists "
                           f"{len(self._tokens)} tokens; export this split too)")
        tensors = read_safetensors(path, framework="numpy")
        if FEATURES not in tensors:
            raise FileFormatError(f"{path}: no tensor {FEATURES!r} (has {sorted(tensors)})")
        bev = tensors[FEATURES]
        if bev.dtype != np.float32 or tuple(bev.shape) != self.manifest.shape:
            raise FileFormatError(f"{path}: a {bev.dtype} map of shape {tuple(bev.shape)}, the manifest says float32 "
                                  f"{self.manifest.shape}")
        return bev


def export_bev(reader, grid: BEVGridConfig, directory: str | Path, source: str, progress: bool = False) -> BEVManifest:
    """Write every keyframe's ``sample.bev`` of ``reader`` into ``directory`` and the manifest last.

    reader: a `NuScenesReader` with a BEV source; grid: its BEV grid. source: what the maps are, recorded in the manifest (e.g.
    ``"raster (privileged, simulated perception), bev config {...}"``). An existing manifest must agree on
    shape, channels, grid and source (so maps of two sources never mix); its tokens are kept (so splits can be
    exported one after another).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    old = BEVManifest.read(directory) if (directory / MANIFEST).is_file() else None
    names = tuple(reader.bev_source.channel_names)
    shape = (len(names), *grid.shape)
    _check_agrees(old, shape, names, grid, source, directory)  # before any work: one directory, one source
    written: list[str] = []
    items: Iterable[int] = range(len(reader))
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="BEV export", leave=False)
    for i in items:
        sample, _ = reader[i]
        bev = np.ascontiguousarray(sample.bev, dtype=np.float32)
        if bev.shape != shape:
            raise ValueError(f"BEV export: keyframe {sample.token} has a map of shape {bev.shape}, expected {shape} "
                             "(the source's channels on its grid)")
        path = feature_path(directory, sample.token)
        tmp = path.with_name(f".{path.name}.tmp")
        write_safetensors({FEATURES: bev}, tmp)
        os.replace(tmp, path)
        written.append(sample.token)
    tokens = tuple(dict.fromkeys((*(old.tokens if old else ()), *written)))  # old first, no repeats
    manifest = BEVManifest(shape=shape, channels=names, grid=grid, source=source, tokens=tokens)
    atomic_json(directory / MANIFEST, manifest.to_json(), indent=1)
    return manifest


def _check_agrees(old: BEVManifest | None, shape, names, grid, source: str, directory: Path) -> None:
    if old is None:
        return
    for what, was, now in (("shape", old.shape, shape), ("channels", old.channels, names), ("grid", old.grid, grid),
                           ("source", old.source, source)):
        if was != now:
            raise ValueError(f"{directory / MANIFEST}: the directory holds maps of another {what} ({was}, this export "
                             f"{now}); export into an empty directory")
