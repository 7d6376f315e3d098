"""The data sections of the config: where the dataset lives (`DataConfig`) and the raster BEV source (`BEVConfig`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from .bev import CHANNELS, BEVGridConfig, BEVHistoryConfig, PerceptionNoiseConfig, history_channel_names


@dataclass(frozen=True)
class DataConfig:
    """Where the dataset lives and, for the synthetic world, how to make it."""

    dataroot: str = ""  # nuScenes-format dataroot (synthetic, or a real nuScenes copy); "" = <demo --out>/data
    version: str = "v1.0-synthetic"  # e.g. v1.0-mini / v1.0-trainval for real nuScenes
    train_split: str = "synthetic_train"
    val_split: str = "synthetic_val"
    n_scenes: int = 10  # synthetic world only
    seed: int = 0
    workers: int = 2  # generator processes
    delta_keyframes: int = 1  # Δt of the world model, in keyframes (0.5 s each)
    map_radius_m: float = 75.0  # vector-map crop around the ego (covers the ±51.2 m BEV at any heading)
    require_maps: bool = True  # a scene without its maps/expansion/<location>.json is an error; false = no maps

    def __post_init__(self) -> None:
        if self.n_scenes < 1:
            raise ValueError(f"{self.n_scenes=} must be >= 1")
        if self.workers < 1:
            raise ValueError(f"{self.workers=} must be >= 1")
        if self.delta_keyframes < 1:
            raise ValueError(f"{self.delta_keyframes=} must be >= 1")
        if self.map_radius_m <= 0:
            raise ValueError(f"{self.map_radius_m=} must be > 0")


@dataclass(frozen=True)
class BEVConfig:
    """The raster BEV source (privileged, simulated perception).

    grid: the BEV grid (ego frame). noise: the perception-noise model.
    history: past keyframes' BEVs aligned into the current frame (`BEVHistoryConfig`). Off by default so
        that a run config saved before it existed (no ``bev.history`` key) reads the channels it was
        trained on; every preset switches it on.
    """

    grid: BEVGridConfig = field(default_factory=BEVGridConfig)
    noise: PerceptionNoiseConfig = field(default_factory=PerceptionNoiseConfig)
    history: BEVHistoryConfig = field(default_factory=BEVHistoryConfig)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The C channel names of B_t: the raster's `CHANNELS`, then the history channels (if enabled)."""
        return history_channel_names(CHANNELS, self.history)
