"""NAVSIM's submission pickle of a model's plans, for navsim's test server or its own evaluator.

    tpsdrive eval model --checkpoint RUN --navsim-root D --maps-root M --split test --scene-filter navtest.yaml \
        --out row.json --plans-out plans.pkl
    tpsdrive eval navsim-submission --plans plans.pkl --out submission.pkl --team-name T --authors "A, B" \
        --email E --institution I --country C [--navsim-version v2]

The layout is the one navsim's ``navsim/planning/script/run_create_submission_pickle.py`` writes
(read at the tags v1.1 and v2.2):

    v2: {"team_name", "authors", "email", "institution", "country / region",
         "first_stage_predictions": [{token: Trajectory}], "second_stage_predictions": [{token: Trajectory}]}
    v1: the same metadata and "predictions": [{token: Trajectory}]

with ``Trajectory`` navsim's dataclass (``navsim.common.dataclasses.Trajectory``: ``poses`` (8, 3)
float32 x, y, heading in the ego frame at 0.5 .. 4 s, ``trajectory_sampling`` nuPlan's
``TrajectorySampling(num_poses=8, time_horizon=4.0, interval_length=0.5)``). Second-stage tokens are
navsim v2's synthetic (reactive) scenes, which this project does not read: that dict is empty.

Writing navsim's classes without navsim: when navsim is importable its own classes are used.
Otherwise stand-in classes with navsim's and nuPlan's module paths and names are registered for the
duration of the dump only, so the pickle names ``navsim.common.dataclasses.Trajectory`` and
``nuplan...TrajectorySampling`` and holds their fields as instance state, which is how Python
pickles a dataclass; loading it where navsim is installed gives navsim's own objects. (Not loaded
by a real navsim install here: the devkit is not installable from the package registries.)
"""

from __future__ import annotations

import contextlib
import importlib
import pickle
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..fileio import atomic_bytes

TRAJECTORY = ("navsim.common.dataclasses", "Trajectory")
SAMPLING = ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling")
FORMATS = ("v1", "v2")
PLAN_SHAPE = (8, 3)

__all__ = ["FORMATS", "SAMPLING", "TRAJECTORY", "SubmissionMeta", "navsim_classes", "write_submission"]


@dataclass(frozen=True)
class SubmissionMeta:
    """The team metadata navsim's submission carries (its hydra config's team_name ... country)."""

    team_name: str
    authors: str
    email: str
    institution: str
    country: str

    def __post_init__(self) -> None:
        for name in ("team_name", "authors", "email", "institution", "country"):
            if not str(getattr(self, name)).strip():
                raise ConfigError(f"navsim submission: --{name.replace('_', '-')} is empty, expected a value")


@contextlib.contextmanager
def navsim_classes():
    """(Trajectory, TrajectorySampling): navsim's / nuPlan's when importable, else stand-ins under their names
    (module docstring), registered in sys.modules (with their parent packages) only inside the block."""
    try:
        real = tuple(getattr(importlib.import_module(m), n) for m, n in (TRAJECTORY, SAMPLING))
    except ImportError:
        real = None
    if real is not None:
        yield real
        return
    added, classes = [], []
    for module, name in (TRAJECTORY, SAMPLING):
        parts = module.split(".")
        for k in range(1, len(parts) + 1):  # pickle imports the module, so every parent package must resolve
            prefix = ".".join(parts[:k])
            if prefix not in sys.modules:
                sys.modules[prefix] = types.ModuleType(prefix)
                added.append(prefix)
        cls = type(name, (), {"__module__": module, "__qualname__": name})
        setattr(sys.modules[module], name, cls)
        classes.append(cls)
    try:
        yield tuple(classes)
    finally:
        for prefix in added:
            sys.modules.pop(prefix, None)


def _instance(cls: type, **state):
    """An instance of cls with these fields as its state, without running its __init__ (as unpickling does)."""
    obj = cls.__new__(cls)
    obj.__dict__.update(state)
    return obj


def write_submission(plans: dict[str, np.ndarray], path: str | Path, meta: SubmissionMeta,
                     navsim_version: str = "v2") -> Path:
    """Write the submission pickle of plans (token -> (8, 3) x, y, heading) atomically; its path."""
    if navsim_version not in FORMATS:
        raise ConfigError(f"--navsim-version {navsim_version!r}, expected one of {', '.join(FORMATS)}")
    if not plans:
        raise ConfigError("navsim submission: no plans, expected one (8, 3) plan per scene token")
    checked = {}
    for token, plan in plans.items():
        a = np.asarray(plan, dtype=np.float32)
        if a.shape != PLAN_SHAPE or not np.isfinite(a).all():
            raise ConfigError(f"navsim submission: the plan of {token!r} has shape {a.shape} or non-finite values, "
                              f"expected {PLAN_SHAPE} finite x, y, heading")
        checked[str(token)] = a
    with navsim_classes() as (trajectory, sampling):
        horizon = _instance(sampling, num_poses=PLAN_SHAPE[0], time_horizon=4.0, interval_length=0.5)
        predictions = {t: _instance(trajectory, poses=a, trajectory_sampling=horizon) for t, a in checked.items()}
        doc = {"team_name": meta.team_name, "authors": meta.authors, "email": meta.email,
               "institution": meta.institution, "country / region": meta.country}
        if navsim_version == "v1":
            doc["predictions"] = [predictions]
        else:
            doc["first_stage_predictions"] = [predictions]
            doc["second_stage_predictions"] = [{}]
        blob = pickle.dumps(doc, protocol=4)
    return atomic_bytes(path, blob)


def read_plans(path: str | Path) -> dict[str, np.ndarray]:
    """token -> (8, 3) plans of `eval model --plans-out`: a .pkl (token -> array) or a tpsdrive.pdm_trajectories/1 .json."""
    path = Path(path)
    if path.suffix == ".json":
        from .pdm.scene import load_trajectories

        return load_trajectories(str(path))
    try:
        with open(path, "rb") as f:
            plans = pickle.load(f)
    except FileNotFoundError:
        raise ConfigError(f"--plans {path}: no such file, expected eval model's --plans-out .pkl or .json") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as e:
        raise ConfigError(f"--plans {path}: not a readable pickle ({type(e).__name__}), expected token -> (8, 3) "
                          "arrays") from None
    if not isinstance(plans, dict):
        raise ConfigError(f"--plans {path}: holds a {type(plans).__name__}, expected a dict token -> (8, 3) array")
    return plans
