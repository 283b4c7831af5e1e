"""A protocol with a blended_matched arm: refused at load without its alpha samples, or with
samples that are not numbers in [0, 1], by a message naming the field (and, when they are
missing, the command that measures them); the shipped example loads."""

from __future__ import annotations

import pytest

from server.config import ROOT
from server.study.plan import trial_plan
from server.study.protocol import ProtocolError, load_protocol, parse_protocol

BASE = """
name: matched
task: racing
conditions: CONDITIONS
texts: {consent: c, instructions: i}
phases:
  - {name: baseline, trials: 1, assistance: none}
  - PRACTICE
"""
CONDITION = "{name: practice, trials: 2, assistance: condition}"


def protocol(conditions: str, practice: str = CONDITION, assist: str = "") -> str:
    return BASE.replace("CONDITIONS", conditions).replace("PRACTICE", practice) + assist


def samples(values: str) -> str:
    return f"assist:\n  blended_matched:\n    alpha_samples: {values}\n"


@pytest.mark.parametrize(
    "text",
    [
        protocol("[psn, blended_matched]"),
        protocol("[psn, blended_matched]", assist="assist:\n  blended_matched: {alpha: 0.8}\n"),
        # used by a phase only (a calibration's mix, a fixed practice) it needs them too
        protocol("[psn]", "{name: calibration, trials: 2, mix: {blended_matched: 1, none: 1}}"),
        protocol("[psn]", "{name: practice, trials: 1, assistance: blended_matched}"),
    ],
)
def test_missing_samples_are_refused_naming_the_field_and_the_command(text: str) -> None:
    with pytest.raises(ProtocolError) as err:
        parse_protocol(text, "m.yaml")
    msg = str(err.value)
    assert msg.startswith("m.yaml: ")
    assert "assist.blended_matched.alpha_samples" in msg
    assert "psnlab matched-alpha --study N" in msg


@pytest.mark.parametrize(
    ("values", "where", "problem"),
    [
        ("[0.2, 1.5]", "assist.blended_matched", "alpha_samples must each be in [0, 1], not 1.5"),
        ("[-0.01]", "assist.blended_matched", "alpha_samples must each be in [0, 1], not -0.01"),
        ("[]", "assist.blended_matched", "alpha_samples must not be empty"),
        (".nan", "assist.blended_matched.alpha_samples", "valid tuple"),
        ("[0.1, high]", "assist.blended_matched.alpha_samples.1", "valid number"),
    ],
)
def test_bad_samples_are_refused_naming_the_field(values: str, where: str, problem: str) -> None:
    with pytest.raises(ProtocolError) as err:
        parse_protocol(protocol("[psn, blended_matched]", assist=samples(values)), "m.yaml")
    msg = str(err.value)
    assert msg.startswith(f"m.yaml: {where}: ") and problem in msg
    assert "alpha_samples" in msg


def test_a_protocol_without_the_arm_needs_no_samples() -> None:
    p = parse_protocol(protocol("[psn, blended, none]"), "m.yaml")
    assert p.assist.blended_matched.alpha_samples is None
    assert p.modes() == {"psn", "blended", "none"}


def test_samples_load_as_a_tuple_and_the_arm_practises_with_them() -> None:
    p = parse_protocol(protocol("[psn, blended_matched]", assist=samples("[0, 0.4, 0.8]")))
    assert p.assist.blended_matched.alpha_samples == (0.0, 0.4, 0.8)
    plan = trial_plan(p, "blended_matched")
    assert [t.assistance for t in plan] == ["none", "blended_matched", "blended_matched"]
    # the frozen protocol (JSON in the database) reads back the same
    again = type(p).model_validate_json(p.model_dump_json())
    assert again.assist.blended_matched == p.assist.blended_matched


def test_the_shipped_example_has_four_arms_and_21_samples() -> None:
    p, _ = load_protocol(ROOT / "study_protocols" / "racing_matched.yaml")
    assert p.conditions == ["psn", "blended", "blended_matched", "none"]
    s = p.assist.blended_matched.alpha_samples
    assert s is not None and len(s) == 21 and list(s) == sorted(s)
    assert 0.0 <= s[0] and s[-1] <= p.assist.psn.alpha  # alpha' = alpha (1 - phi) <= alpha
    assert p.assist.blended_matched.replan_s == p.assist.psn.replan_s
