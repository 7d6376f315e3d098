"""The README's commands stay true: every `tpsdrive ...` line of its code blocks parses with today's CLI, and the
configs it names load (with its `--set` overrides). A renamed flag or preset fails here, not for a reader."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from tpsdrive.cli import build_parser
from tpsdrive.config import load_config

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_commands() -> list[str]:
    """The `tpsdrive` commands of the README's fenced code blocks (backslash continuations joined, comments cut)."""
    commands, in_block, pending = [], False, ""
    for line in README.read_text().splitlines():
        if line.startswith("```"):
            in_block, pending = not in_block, ""
            continue
        if not in_block:
            continue
        text = pending + line.strip()
        if text.endswith("\\"):
            pending = text[:-1] + " "
            continue
        pending = ""
        text = re.sub(r"\s+#.*$", "", text)
        if not re.match(r"([A-Z_]+=\S*\s+)*(\.venv/bin/)?tpsdrive\s", text):
            continue  # not a command line (YAML, Python, output)
        words = shlex.split(text)
        while words and re.fullmatch(r"[A-Z_]+=\S*", words[0]):  # leading environment assignments
            words = words[1:]
        if words and words[0] in ("tpsdrive", ".venv/bin/tpsdrive"):
            commands.append(" ".join(shlex.quote(w) for w in words))
    # and the complete ones written inline in the prose: with flags, and without a synopsis' [optional] part,
    # ... or CAPITAL placeholder (`tpsdrive train sft` alone names a command, it is not one)
    prose = re.sub(r"```.*?```", "", README.read_text(), flags=re.S)
    for inline in re.findall(r"`(tpsdrive [^`]+)`", prose.replace("\n", " ")):
        words = inline.split()
        synopsis = re.search(r"\[|\.\.\.|…|\{", inline) or any(re.fullmatch(r"[A-Z][A-Z_.]*", w) for w in words)
        if not synopsis and any(w.startswith("--") for w in words) and "--help" not in words:
            commands.append(" ".join(words))
    return commands


COMMANDS = readme_commands()


def test_the_readme_shows_commands():
    assert len(COMMANDS) >= 10, COMMANDS
    assert any(c.startswith("tpsdrive train detector") for c in COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_a_readme_command_parses_and_its_config_loads(command):
    words = shlex.split(command)[1:]
    args = build_parser().parse_args(words)  # argparse exits (SystemExit 2) on an unknown flag or subcommand
    config = getattr(args, "config", None)
    if config is not None:
        load_config(Path(README.parent, config), list(getattr(args, "set", None) or []))
