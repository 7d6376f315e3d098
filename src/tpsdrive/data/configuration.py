"""The data sections of the config: where the dataset lives (`DataConfig`) and the BEV source (`BEVConfig`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from .bev import CHANNELS, BEVGridConfig, BEVHistoryConfig, PerceptionNoiseConfig, history_channel_names


DATA_FORMATS = ("nuscenes", "navsim")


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
    # NAVSIM (format: navsim): dataroot = $OPENSCENE_DATA_ROOT (navsim_logs/<split>/, sensor_blobs/<split>/),
    # train_split / val_split its log splits (trainval, test, mini), each filtered by navsim's scene-filter yaml
    # (navtrain.yaml, navtest.yaml; "" = every scene), maps_root nuPlan's maps ($NUPLAN_MAPS_ROOT).
    format: str = "nuscenes"  # nuscenes (real or synthetic nuScenes layout) | navsim (OpenScene logs)
    maps_root: str = ""
    train_scene_filter: str = ""
    val_scene_filter: str = ""

    def __post_init__(self) -> None:
        if self.format not in DATA_FORMATS:
            raise ValueError(f"data.format={self.format!r}, expected one of {DATA_FORMATS}")
        if self.n_scenes < 1:
            raise ValueError(f"{self.n_scenes=} must be >= 1")
        if self.workers < 1:
            raise ValueError(f"{self.workers=} must be >= 1")
        if self.delta_keyframes < 1:
            raise ValueError(f"{self.delta_keyframes=} must be >= 1")
        if self.map_radius_m <= 0:
            raise ValueError(f"{self.map_radius_m=} must be > 0")


BEV_SOURCES = ("raster", "precomputed", "camera")


@dataclass(frozen=True)
class BEVConfig:
    """The BEV B_t a model reads: which source makes it, on which grid.

    source: ``raster`` (privileged, simulated perception: the GT map and boxes through `noise`, with the
        aligned past keyframes of `history`), ``precomputed`` (maps read by sample token from
        `features_dir`, e.g. a user's BEVFormer export or `tpsdrive bev export`; `bev_precomputed.py`), or
        ``camera`` (the learned six-camera encoder of `camera_dir`, `tpsdrive train bev`; `bev_camera.py`).
    grid: the BEV grid (ego frame); a precomputed directory's manifest must have the same.
    noise / history: the raster's perception-noise model and its history (`BEVHistoryConfig`; off by default so
        that a run config saved before it existed, no ``bev.history`` key, reads the channels it was trained
        on; every preset switches it on). Not used by ``precomputed``: its maps are B_t as exported.
    features_dir: the precomputed source's directory. camera_dir: the camera source's encoder (a `train bev`
        output directory or its ``camera_bev/`` export).
    """

    grid: BEVGridConfig = field(default_factory=BEVGridConfig)
    noise: PerceptionNoiseConfig = field(default_factory=PerceptionNoiseConfig)
    history: BEVHistoryConfig = field(default_factory=BEVHistoryConfig)
    source: str = "raster"
    features_dir: str = ""
    camera_dir: str = ""

    def __post_init__(self) -> None:
        if self.source not in BEV_SOURCES:
            raise ValueError(f"bev.source={self.source!r}, expected one of {BEV_SOURCES}")
        if self.source == "precomputed" and not self.features_dir:
            raise ValueError("bev.source=precomputed needs bev.features_dir (the directory `tpsdrive bev export` "
                             "or the user's exporter wrote)")

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The C channel names of B_t: the raster's `CHANNELS`, then the history channels (if enabled); for
        ``precomputed``, the names its manifest lists."""
        if self.source == "precomputed":
            from .bev_precomputed import BEVManifest

            return BEVManifest.read(self.features_dir).channels
        if self.source == "camera":
            if not self.camera_dir:
                raise ValueError("bev.source=camera: the channels are the encoder's; set bev.camera_dir (the "
                                 "`tpsdrive train bev` output)")
            from .bev_camera import camera_bev_config

            return camera_bev_config(self.camera_dir).channel_names
        return history_channel_names(CHANNELS, self.history)
