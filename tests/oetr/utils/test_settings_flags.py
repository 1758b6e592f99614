"""Flags generated from settings dataclasses (oetr.utils.settings_flags), and the settings oetr's commands build
from them."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

import pytest

from oetr.cli.common import guidance_settings
from oetr.cli.main import build_parser
from oetr.eval.settings import EvaluationSettings
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.first_pass import MatchesOverlap
from oetr.hloc.match import MatchSettings
from oetr.utils.settings_flags import add_setting_flags, flag_values, setting, setting_flags


@dataclass(frozen=True)
class _Base:
    size: int = setting(3, "a size", "sizes", type=int)
    hidden: float = 1.0  # not a flag


@dataclass(frozen=True)
class _Child(_Base):
    size: int = setting(5, "a bigger size (default five)", "sizes", type=int)
    names: tuple[str, ...] = setting(("a",), "names", flag="name", type=lambda t: tuple(t.split(",")))


def test_fields_become_flags_with_their_defaults_help_and_groups():
    parser = argparse.ArgumentParser()
    add_setting_flags(parser, _Child)
    assert [f.name for f in setting_flags(_Child)] == ["size", "names"]  # the child's size in its parent's place
    args = parser.parse_args([])
    assert flag_values(args, _Child) == {"size": 5, "names": ("a",)}
    assert _Child(**flag_values(parser.parse_args(["--size", "7", "--name", "x,y"]), _Child)) == _Child(
        7, 1.0, ("x", "y")
    )
    text = parser.format_help()
    assert "sizes:" in text and "a bigger size (default five)" in text and "(default a)" in text
    assert "--hidden" not in text


def test_prefix_and_unset_flags():
    parser = argparse.ArgumentParser()
    add_setting_flags(parser, _Base, prefix="first", unset=True)
    assert flag_values(parser.parse_args([]), _Base, prefix="first", unset=True) == {}
    args = parser.parse_args(["--first-size", "9"])
    assert args.first_size == 9 and flag_values(args, _Base, prefix="first", unset=True) == {"size": 9}


def _subcommand(name: str, argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args([name, *argv])


MATCH_REQUIRED = ["--images", "i", "--pairs", "p", "--out", "o"]


@pytest.mark.parametrize("settings", [MatchSettings, EvaluationSettings])
def test_the_defaults_of_oetr_commands_are_the_settings_defaults(settings):
    argv = MATCH_REQUIRED if settings is MatchSettings else ["--shards", "s", "--out", "o"]
    args = _subcommand("match" if settings is MatchSettings else "evaluate", argv)
    overlap = {"overlap": args.overlap} if settings is MatchSettings else {}
    assert guidance_settings(args, settings, **overlap) == settings(**overlap)
    assert flag_values(args, MatchesOverlap, prefix="matches") == {"matcher": "sift", "long_side": 320}


def test_evaluate_flags_reach_every_field():
    argv = ["--shards", "s", "--out", "o", "--long-side", "native", "--min-matches", "5", "--box-margin", "0.25"]
    argv += ["--model-threads", "2", "--estimator", "poselib,ransac,poselib", "--ransac-threshold", "1.5"]
    argv += ["--sweep", "1,2", "--plain-enough", "0"]
    settings = guidance_settings(_subcommand("evaluate", argv), EvaluationSettings)
    expected = EvaluationSettings(
        long_side=None,
        min_matches=5,
        box_margin=0.25,
        model_threads=2,
        estimators=("poselib", "ransac"),
        ransac_threshold=1.5,
        threshold_sweep=(1.0, 2.0),
        check=GuidanceCheck(plain_enough=0),
    )
    assert settings == expected
    always = guidance_settings(
        _subcommand("evaluate", ["--shards", "s", "--out", "o", "--guidance", "always"]), EvaluationSettings
    )
    assert always.check is None


def test_match_flags_reach_every_field():
    argv = [*MATCH_REQUIRED, "--keypoints", "per-pair", "--merge-radius", "2.5", "--max-pixels", "1000"]
    args = _subcommand("match", argv)
    settings = guidance_settings(args, MatchSettings, overlap=args.overlap)
    assert (settings.keypoints, settings.merge_radius, settings.max_pixels) == ("per-pair", 2.5, 1000)
    flags = {a.dest for a in build_parser()._subparsers._group_actions[0].choices["match"]._actions}
    assert {f.name for f in setting_flags(MatchSettings)} <= flags
    assert {f.name for f in dataclasses.fields(MatchSettings)} - flags == {"min_box_side", "check"}
