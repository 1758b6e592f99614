"""The README runs as written: every ``datagen``, ``oetr`` and ``oetr-train`` command it shows names a subcommand and
flags that exist, every ``make`` target is in the Makefile, every file and link it names is there, and its Python
imports import."""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from datagen.cli.main import build_parser as datagen_parser
from oetr.cli.main import build_parser as oetr_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def blocks(language: str) -> list[str]:
    """The README's fenced code blocks in ``language``."""
    return re.findall(rf"```{language}\n(.*?)```", README.read_text(), re.S)


def commands() -> list[list[str]]:
    """Every shell command of the README's bash blocks, continuation lines joined, comments dropped."""
    found = []
    for block in blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            if line and not line.startswith("#"):
                found.append(shlex.split(line))
    return found


def flags(words: list[str]) -> list[str]:
    return [w.split("=")[0] for w in words if w.startswith("-")]


def subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert name in action.choices, f"no subcommand {name!r}"
    return action.choices[name]


def known_flags(parser: argparse.ArgumentParser) -> set[str]:
    return {option for action in parser._actions for option in action.option_strings}


@pytest.mark.parametrize("program, parser", [("datagen", datagen_parser), ("oetr", oetr_parser)])
def test_every_cli_command_and_flag_exists(program, parser):
    shown = [c for c in commands() if c[0] == program]
    assert shown, f"the README shows no {program} command"
    top = parser()
    for command in shown:
        words = command[1:]
        while words and words[0].startswith("-"):  # global flags before the subcommand
            assert words[0] in known_flags(top), f"{program} {words[0]}"
            words = words[1:]
        sub = subparser(top, words[0])
        unknown = [f for f in flags(words[1:]) if f not in known_flags(sub)]
        assert not unknown, f"{' '.join(command)}: no such flag(s) {unknown}"


def test_every_training_command_and_file_exists():
    shown = [c for c in commands() if c[0] == "oetr-train"]
    assert shown
    help_text = subprocess.run(
        [sys.executable, "-m", "training.cli", "fit", "--help"], capture_output=True, text=True, cwd=ROOT
    ).stdout
    for command in shown:
        assert command[1] in ("fit", "validate", "test", "predict"), command
        for flag in flags(command[2:]):
            assert flag in ("-c", "--config") or f"{flag} " in help_text or f"{flag}=" in help_text, flag
        config = command[command.index("-c") + 1]
        assert (ROOT / config).is_file(), config


def test_make_targets_files_and_links_exist():
    makefile = (ROOT / "Makefile").read_text()
    for command in commands():
        if command[0] == "make":
            assert re.search(rf"^{command[1]}:", makefile, re.M), f"make {command[1]}"
        if command[:2] == [".venv/bin/python"] or command[0].endswith("python"):
            assert (ROOT / command[1]).is_file(), command[1]
    text = README.read_text()
    for link in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        assert link.startswith("https://") or (ROOT / link).is_file(), link  # the web is not reachable here
    for path in re.findall(r"`((?:training/configs|oetr|datagen|bench|docs)/[\w./-]+\.(?:yaml|py|md))`", text):
        assert (ROOT / path).is_file(), path


def test_python_examples_import():
    for block in blocks("python"):
        for line in block.splitlines():
            if line.startswith(("from ", "import ")):
                exec(line, {})  # the README's own import lines
