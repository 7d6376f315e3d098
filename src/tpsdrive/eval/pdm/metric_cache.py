"""The PDM metric cache: every scene's ground-truth-only part, computed once per scene set and rules.

    tpsdrive eval pdm-cache --scenes navtest_scenes.json --rules navsim-v2 --workers 16 [--cache-dir DIR]
                            [--backend processes|ray] [--ray-address ADDR]
    tpsdrive eval pdm --scenes navtest_scenes.json --trajectories plans.json --rules navsim-v2 [--cache-dir DIR]

What is cached per scene (``evaluate.scene_reference``): the raw progress of the PDM-Closed plan
that EP is normalised by, and the human's sub-scores for the v2 human filter — what navsim's
``run_metric_caching`` stores per token besides the scene itself. Scoring an agent then pays for
the agent's own simulation and sub-scores only (``benchmarks/bench_pdm.py``).

Layout (default DIR = ``<scenes file>.pdm_cache``)::

    DIR/manifest.json                  {"format": "tpsdrive.pdm_metric_cache/1", "rules", "config", "config_key"}
    DIR/entries/<kk>/<key>.json        {"token", "key", "reference"}   one per scene
    DIR/failures.json                  {"failures": {token: reason}} of the last run (absent when none failed)

``key`` = SHA-256 of the scene (its JSON), the previous scene's human plan (the human's EC reads
it) and ``config_key`` (the rules and every threshold, ``CACHE_VERSION``): a changed scene, rule
or code version is a different key, so an entry is never reused for what it was not computed for,
and one directory holds the entries of several rule sets side by side. Entries are written one
by one, atomically, as results arrive, by the driver process (workers only compute, so a cluster
needs no shared file system): a run that is killed keeps every finished scene, and the next run
computes only the missing ones (resumable). A scene whose computation raises is recorded with its
reason (``ExceptionType: message``) in failures.json and in the report, and retried next run.

Backends: ``processes`` (default; a fork pool on this machine, ``workers`` processes, results in
completion order), ``ray`` (tasks of ``chunk`` scenes on a Ray cluster: ``ray_address`` of a
running cluster, else a single-node cluster on this machine with ``workers`` CPUs; Ray removed its
``local_mode`` in 2.x, so the tests run that single-node cluster). Ray is optional
(``pip install "tpsdrive[ray]"``).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import time
import warnings
from collections import Counter
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path

import numpy as np

from ...errors import ConfigError
from ...fileio import atomic_json
from .evaluate import CACHE_VERSION, PDMEvalConfig, scene_reference
from .scene import PDMScene, SceneFormatError
from .scorer import SceneGeometry

CACHE_FORMAT = "tpsdrive.pdm_metric_cache/1"
BACKENDS = ("processes", "ray")

__all__ = ["BACKENDS", "CACHE_FORMAT", "CacheReport", "build_cache", "config_key", "default_cache_dir", "scene_keys"]


@dataclass
class CacheReport:
    """What one `build_cache` call did: scenes asked for, entries written / reused, failures by reason."""

    n_scenes: int
    written: int = 0
    reused: int = 0
    failures: dict[str, str] = field(default_factory=dict)  # token -> reason
    runtime_s: float = 0.0
    backend: str = "processes"
    workers: int = 1
    cache_dir: str = ""

    @property
    def failed(self) -> int:
        return len(self.failures)

    def by_reason(self) -> dict[str, int]:
        return dict(Counter(r.split(":", 1)[0] for r in self.failures.values()).most_common())

    def summary(self) -> str:
        reasons = ", ".join(f"{k} {v}" for k, v in self.by_reason().items())
        return (f"{self.n_scenes} scenes: {self.written} written, {self.reused} reused, {self.failed} failed"
                f"{f' ({reasons})' if reasons else ''}; {self.runtime_s:.1f} s, {self.backend} x {self.workers} "
                f"-> {self.cache_dir}")

    def check(self, what: str) -> None:
        """Raise SceneFormatError (one line, naming `what` and the first failure) if any scene failed."""
        if self.failures:
            token, reason = next(iter(self.failures.items()))
            raise SceneFormatError(f"{what}: {self.failed} of {self.n_scenes} scenes could not be scored "
                                   f"(first: {token!r}: {reason})")

    def to_json(self) -> dict:
        return {**asdict(self), "failed": self.failed, "failures_by_reason": self.by_reason()}


def default_cache_dir(scenes_path: str | Path) -> Path:
    return Path(f"{scenes_path}.pdm_cache")


def config_key(cfg: PDMEvalConfig) -> str:
    blob = json.dumps({"cfg": asdict(cfg), "v": CACHE_VERSION}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def scene_keys(scenes: list[PDMScene], cfg: PDMEvalConfig) -> list[str]:
    """The cache key of every scene (module docstring)."""
    ck = config_key(cfg)
    by_token = {s.token: s for s in scenes}
    keys = []
    for s in scenes:
        h = hashlib.sha256(ck.encode())
        _digest(h, s)
        prev = by_token.get(s.previous_token)
        _digest(h, None if prev is None else np.asarray(prev.human, dtype=np.float64))
        keys.append(h.hexdigest())
    return keys


def _digest(h, value) -> None:
    """Feed everything a scene holds into h: arrays as their dtype, shape and bytes (no JSON: a NAVSIM scene's
    JSON costs ~0.1 s to write), dataclasses field by field, containers item by item, scalars by repr."""
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        h.update(f"a{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif is_dataclass(value) and not isinstance(value, type):
        h.update(type(value).__name__.encode())
        for f in fields(value):
            h.update(f.name.encode())
            _digest(h, getattr(value, f.name))
    elif isinstance(value, dict):
        h.update(b"{")
        for k in sorted(value):
            h.update(repr(k).encode())
            _digest(h, value[k])
        h.update(b"}")
    elif isinstance(value, (list, tuple)):
        h.update(b"[")
        for v in value:
            _digest(h, v)
        h.update(b"]")
    else:
        h.update(repr(value).encode())


def _entry_path(cache_dir: Path, key: str) -> Path:
    return cache_dir / "entries" / key[:2] / f"{key}.json"


def _read_entry(path: Path, key: str) -> dict | None:
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError):
        return None  # missing or broken: computed again, never trusted
    return doc.get("reference") if isinstance(doc, dict) and doc.get("key") == key else None


# --- workers --------------------------------------------------------------------------------------
_WORK: dict = {}


def _compute(scene: PDMScene, previous_human, cfg: PDMEvalConfig) -> tuple[dict | None, str | None]:
    try:
        return scene_reference(scene, SceneGeometry(scene), previous_human, cfg), None
    except Exception as e:  # noqa: BLE001 — one bad scene must not stop 12,000 others; its reason is reported
        return None, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"


def _process_job(i: int) -> tuple[int, dict | None, str | None]:
    scene = _WORK["scenes"][i]
    prev = _WORK["by_token"].get(scene.previous_token)
    return (i, *_compute(scene, None if prev is None else prev.human, _WORK["cfg"]))


def _ray_chunk(items: list[tuple[int, PDMScene, np.ndarray | None]], cfg: PDMEvalConfig) -> list:
    return [(i, *_compute(scene, prev, cfg)) for i, scene, prev in items]


def _run_processes(todo: list[int], workers: int):
    if workers <= 1 or len(todo) < 2:
        yield from map(_process_job, todo)
        return
    with mp.get_context("fork").Pool(min(workers, len(todo))) as pool:
        yield from pool.imap_unordered(_process_job, todo, chunksize=max(1, min(32, len(todo) // (8 * workers))))


def _run_ray(todo: list[int], workers: int, address: str | None, chunk: int):
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install 'tpsdrive[ray]' (or pip install ray)") from None
    started = not ray.is_initialized()
    if started:
        kw = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **kw)
    try:
        remote = ray.remote(_ray_chunk)
        cfg_ref = ray.put(_WORK["cfg"])
        scenes, by_token = _WORK["scenes"], _WORK["by_token"]
        pending = []
        for start in range(0, len(todo), chunk):
            items = []
            for i in todo[start:start + chunk]:
                prev = by_token.get(scenes[i].previous_token)
                items.append((i, scenes[i], None if prev is None else prev.human))
            pending.append(remote.remote(items, cfg_ref))
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield from ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


# --- the driver -----------------------------------------------------------------------------------
def build_cache(scenes: list[PDMScene], cache_dir: str | Path, cfg: PDMEvalConfig = PDMEvalConfig(),
                rules: str = "project", workers: int = 1, backend: str = "processes",
                ray_address: str | None = None, chunk: int = 64) -> tuple[list[dict | None], CacheReport]:
    """Every scene's reference (None where it failed), from the cache where present, else computed and written.

    A cache directory that cannot be written is a warning: the references are still returned (computed).
    """
    if backend not in BACKENDS:
        raise ConfigError(f"--backend {backend!r}, expected one of {', '.join(BACKENDS)}")
    t0 = time.perf_counter()
    cache_dir = Path(cache_dir)
    report = CacheReport(n_scenes=len(scenes), backend=backend, workers=workers, cache_dir=str(cache_dir))
    keys = scene_keys(scenes, cfg)
    refs: list[dict | None] = [_read_entry(_entry_path(cache_dir, k), k) for k in keys]
    todo = [i for i, r in enumerate(refs) if r is None]
    report.reused = len(scenes) - len(todo)
    writable = _prepare(cache_dir, cfg, rules) if todo else True
    _WORK.update(scenes=scenes, by_token={s.token: s for s in scenes}, cfg=cfg)
    results = (_run_ray(todo, workers, ray_address, chunk) if backend == "ray" else _run_processes(todo, workers))
    try:
        for i, ref, reason in results:
            if reason is not None:
                report.failures[scenes[i].token] = reason
                continue
            refs[i] = ref
            if writable:
                writable = _write_entry(cache_dir, keys[i], scenes[i].token, ref)
                report.written += int(writable)
    finally:
        _WORK.clear()
    if todo and writable:
        _write_failures(cache_dir, report.failures)
    report.runtime_s = time.perf_counter() - t0
    return refs, report


def _prepare(cache_dir: Path, cfg: PDMEvalConfig, rules: str) -> bool:
    try:
        (cache_dir / "entries").mkdir(parents=True, exist_ok=True)
        atomic_json(cache_dir / "manifest.json", {"format": CACHE_FORMAT, "rules": rules,
                                                   "config_key": config_key(cfg), "config": asdict(cfg)}, indent=1)
        return True
    except OSError as e:
        _warn(cache_dir, e)
        return False


def _write_entry(cache_dir: Path, key: str, token: str, ref: dict) -> bool:
    path = _entry_path(cache_dir, key)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_json(path, {"token": token, "key": key, "reference": ref})
        return True
    except OSError as e:
        _warn(cache_dir, e)
        return False


def _write_failures(cache_dir: Path, failures: dict[str, str]) -> None:
    path = cache_dir / "failures.json"
    try:
        if failures:
            atomic_json(path, {"failures": failures}, indent=1)
        elif path.exists():
            os.remove(path)
    except OSError as e:
        _warn(cache_dir, e)


def _warn(cache_dir: Path, e: OSError) -> None:
    warnings.warn(f"{cache_dir}: the metric cache was not written ({e.strerror or e}); the next run computes the "
                  "references again", stacklevel=3)
