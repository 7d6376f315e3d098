"""Every numeric config field at 0, a negative value and NaN: either accepted, or one ConfigError line naming the key.

(No traceback, no other exception type: a value that slips through `__post_init__` and breaks later — a division by
zero in a stage, an empty range — would fail here as the wrong exception.)
"""

from __future__ import annotations

import dataclasses
import typing

import pytest

from tpsdrive.config import ConfigError, TPSDriveConfig, load_config


def _numeric_leaves(cls, prefix: str = "") -> list[tuple[str, type]]:
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(kind):
            out += _numeric_leaves(kind, key + ".")
        elif kind in (int, float):
            out.append((key, kind))
    return out


LEAVES = _numeric_leaves(TPSDriveConfig)


def test_the_matrix_covers_the_config():
    keys = {k for k, _ in LEAVES}
    assert len(LEAVES) > 100 and {"stage0.steps", "stage0.lr", "data.n_scenes", "bev.grid.resolution_m"} <= keys


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_every_numeric_field_is_accepted_or_one_line_naming_it(value):
    refused = 0
    for key, kind in LEAVES:
        if value == "nan" and kind is int:
            continue
        try:
            load_config("configs/demo.yaml", [f"{key}={value}"])
        except ConfigError as e:
            text = str(e)
            assert "\n" not in text, (key, text)
            assert key.split(".")[-1] in text, f"{key}={value}: the error does not name the key: {text}"
            refused += 1
    assert refused > 0
    if value == "nan":  # no float field takes NaN
        assert refused == sum(kind is float for _, kind in LEAVES)
