"""The shared argument checks: what they accept, and errors that name the argument."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from matbp_envs.model import check_choice

MODES = ("log", "linear", "none")


@given(value=st.one_of(st.sampled_from(MODES), st.text(max_size=8)))
def test_check_choice_accepts_exactly_the_choices(value):
    if value in MODES:
        assert check_choice("mode", value, MODES) == value
    else:
        with pytest.raises(ValueError, match=re.escape(f"mode must be one of {list(MODES)}, got {value!r}")):
            check_choice("mode", value, MODES)


def test_check_choice_returns_the_plain_choice_for_a_numpy_string():
    out = check_choice("mode", np.str_("log"), MODES)
    assert out == "log" and type(out) is str


@pytest.mark.parametrize(
    "value", [None, True, 0, 1.5, np.array(["log"]), np.array(["log", "none"]), ["log"], ("log",), b"log"]
)
def test_check_choice_never_matches_a_value_of_another_type(value):
    # an array compared with == would give an array (ambiguous truth value): no comparison happens
    with pytest.raises(ValueError, match=r"^mode must be one of \['log', 'linear', 'none'\], got "):
        check_choice("mode", value, MODES)


def test_check_choice_takes_none_as_a_choice():
    assert check_choice("render_mode", None, (None, "ansi")) is None
    with pytest.raises(ValueError, match=r"render_mode must be one of \[None, 'ansi'\], got 'human'"):
        check_choice("render_mode", "human", (None, "ansi"))
