"""tpsdrive.keys holds every cross-module dict key: no module of src/ spells one as a string literal.

The check walks src/ with `ast`: a subscript `d["..."]`, a `d.get("...")` / `d.pop("...")`, or a dict-literal key
whose string is one of the keys' values is a violation unless the (file, word) is listed below with why the
word names something else there (a JSON row, a config section, a file format's field, ...).
"""

from __future__ import annotations

import ast
from pathlib import Path

import tpsdrive
from tpsdrive import keys

SRC = Path(tpsdrive.__file__).parent
VALUES = {v for k, v in vars(keys).items() if k.isupper() and isinstance(v, str)}

# (path relative to src/tpsdrive, the string): the same word naming something that is not one of these dicts
NOT_KEYS = {
    ("training/stage3_grpo.py", "valid"),  # its rollout record, one module's own dict
    ("training/stage0_detector.py", "bev"),  # run_config.json: the config section `bev`
    ("training/stage1_tokenizer.py", "bev"),  # idem
    ("training/stage2_sft.py", "bev"),  # idem
    ("training/stage3_grpo.py", "bev"),  # idem
    ("vlm/inference.py", "bev"),  # idem
    ("closedloop/sensing.py", "bev"),  # idem
    ("data/scene/template.py", "command"),  # the scene template's field s_t.command
    ("data/sft_dataset.py", "command"),  # SFTSamples' array names and its build rows (a file format of its own)
    ("data/sft_dataset.py", "trajectory"),  # idem
    ("data/sft_dataset.py", "trajectory_valid"),  # idem
    ("data/sft_dataset.py", "valid"),  # idem
    ("data/sft_dataset.py", "tokens"),  # dataset_record: the fingerprint's fields
    ("data/sft_dataset.py", "labels"),  # idem
    ("data/world/raycast.py", "class_index"),  # the world's box arrays
    ("data/world/writer.py", "index"),  # nuScenes' category table field
    ("eval/pdm/scene.py", "ego"),  # the PDM scene JSON
    ("data/bev_precomputed.py", "tokens"),  # the features manifest (a file format of its own)
    ("eval/planning.py", "tokens"),  # the planning .npz arrays (docs/metrics.md)
    ("eval/planning.py", "valid"),  # idem
    ("experiments/tokenizer_ablation.py", "perplexity"),  # the ablation's result row
}


def literal_keys(tree: ast.AST):
    """(line, string) of every string used as a dict key in ``tree``."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant) and isinstance(node.slice.value, str):
            yield node.lineno, node.slice.value
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("get", "pop", "setdefault") \
                and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            yield node.lineno, node.args[0].value
        elif isinstance(node, ast.Dict):
            for k in node.keys:
                if isinstance(k, ast.Constant) and isinstance(k.value, str):
                    yield k.lineno, k.value


def violations(root: Path = SRC) -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel == "keys.py":
            continue
        for line, s in literal_keys(ast.parse(path.read_text(), str(path))):
            if s in VALUES and (rel, s) not in NOT_KEYS:
                out.append(f"{rel}:{line}: {s!r}")
    return out


def test_src_spells_no_key_as_a_literal():
    assert violations() == []


def test_the_check_finds_a_planted_literal(tmp_path):
    (tmp_path / "m.py").write_text("def f(batch):\n    return batch['input_ids'], {'trajectory': 1}, batch.get('cond')\n")
    assert violations(tmp_path) == ["m.py:2: 'input_ids'", "m.py:2: 'trajectory'", "m.py:2: 'cond'"]


def test_keys_are_unique_per_group_and_the_cache_format_is_pinned():
    # the condition cache's strings are stored in conditions.safetensors: renaming them orphans every cache
    assert (keys.COND, keys.COND_CACHE_MASK) == ("cond", "mask")
    # transformers reads these names from the batch (model(**batch))
    assert (keys.INPUT_IDS, keys.ATTENTION_MASK, keys.PIXEL_VALUES, keys.IMAGE_GRID_THW) == (
        "input_ids", "attention_mask", "pixel_values", "image_grid_thw")
    prompt = [keys.INPUT_IDS, keys.ATTENTION_MASK, keys.LABELS, keys.PIXEL_VALUES, keys.IMAGE_GRID_THW, keys.PREFIX_LEN,
              keys.SCENE_POSITIONS, keys.SCENE_MASK, keys.WORLD_POSITIONS, keys.ACTION_POSITIONS, keys.ACTION_MASK,
              keys.MARKER_POSITIONS, keys.MARKER_MASK, keys.COND_POSITIONS, keys.COND_MASK, keys.RESIDUAL_CODES,
              keys.CURRENT_RESIDUAL_CODES, keys.TRAJECTORY, keys.TRAJECTORY_VALID, keys.EGO_STATUS, keys.COMMAND]
    assert len(set(prompt)) == len(prompt)
