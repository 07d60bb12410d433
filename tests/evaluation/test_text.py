"""Numbers as text: the decimals the tables promise, and short figures for a diverging policy."""

import math
import re

from hypothesis import given
from hypothesis import strategies as st

from matbp_envs.evaluation.text import fixed

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e300, max_value=1e300)


@given(x=finite, decimals=st.integers(0, 4), signed=st.booleans())
def test_fixed_reads_back_as_the_number(x, decimals, signed):
    text = fixed(x, decimals, signed)
    value = float(text)
    if abs(x) < 1e4:
        assert re.fullmatch(r"[+-]?\d+" + (rf"\.\d{{{decimals}}}" if decimals else ""), text)
        assert abs(value - x) <= 0.5 * 10.0**-decimals * (1 + 1e-9) + 1e-12
    else:  # three significant digits
        assert math.isclose(value, x, rel_tol=5e-3) and len(re.sub(r"e.*|[^0-9]", "", text)) <= 3
    assert text[0] in "+-" if signed else text[0] != "+"
    if value == 0:
        assert not text.startswith("-")


def test_fixed_examples():
    assert fixed(None) == "n/a"
    assert fixed(-0.0004, 3, signed=True) == "+0.000"
    assert fixed(-0.0004, 3) == "0.000"
    assert fixed(3.7100883796189856e16, 3, signed=True) == "+3.71e+16"
    assert fixed(9999.994, 2) == "9999.99"
