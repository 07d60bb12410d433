"""The batched scheduling core: the AoI cap, one slot against a by-hand count, the tie-break."""

from __future__ import annotations

import re

import numpy as np
import pytest

from matbp_envs.core.scheduling import SchedulingModel, aoi_cap
from matbp_envs.core.streams import channel_rng
from matbp_envs.model import AgentType, Network

HUGE = AgentType(A=1e200, share=0.5, name="huge")
CALM = AgentType(A=0.5, share=0.5, name="calm")


FAST = AgentType(A=3.0, share=0.5, name="fast")


def first_above(limit):
    """The first tau with c(tau) = tau sum_{l<tau} 9^l above ``limit`` (type FAST): a direct scan."""
    return next(t for t in range(1, 2000) if t * sum(9.0**l for l in range(t)) > limit)


@pytest.mark.parametrize("counts", [(5, 5), (0, 10)], ids=["with agents", "without agents"])
def test_the_overflow_messages_in_full(counts):
    absent = " (it has no agents: leave it out of agent_types)" if counts[0] == 0 else ""
    # A = 1e200: c(1) = C_W = 1 but the closed form is NaN from a^tau = inf, not a number either
    net = Network(types=(HUGE, CALM), counts=counts, capacity=2, erasure_prob=0.1)
    expected = (
        f"the slot cost c(tau) of type 0 (huge){absent} exceeds 1e+100 from tau = 1, "
        "so no AoI cap (max_age) keeps the costs finite"
    )
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        aoi_cap(net)
    net = Network(types=(FAST, CALM), counts=counts, capacity=2, erasure_prob=0.1)
    cap, tau = first_above(1e100) - 1, first_above(1e300)
    assert aoi_cap(net) == cap
    expected = (
        f"max_age = {tau} is too large: the slot cost c(tau) of type 0 (fast){absent} exceeds 1e+300 "
        f"from tau = {tau}; use at most {cap}"
    )
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        aoi_cap(net, tau)
    assert aoi_cap(net, tau - 1) == tau - 1


def test_an_explicit_cap_without_a_fallback_suggests_none():
    steep = AgentType(A=1.0, C_W=1e295, share=0.5, name="steep")  # c(tau) = 1e295 tau^2
    net = Network(types=(steep, CALM), counts=(3, 3), capacity=2, erasure_prob=0.1)
    tau = next(t for t in range(1, 2000) if 1e295 * t * t > 1e300)
    with pytest.raises(ValueError, match=rf"exceeds 1e\+300 from tau = {tau}$"):
        aoi_cap(net, tau)


def test_a_cost_equal_to_the_explicit_limit_is_allowed():
    # A = 1: w(tau) = C_W tau exactly, so c(1) = C_W = 1e300 sits on the limit and c(2) = 4e300 above
    edge = AgentType(A=1.0, C_W=1e300, share=1.0, name="edge")
    net = Network(types=(edge,), counts=(4,), capacity=1, erasure_prob=0.0)
    assert aoi_cap(net, 1) == 1
    with pytest.raises(ValueError, match="from tau = 2"):
        aoi_cap(net, 2)


@pytest.mark.parametrize("bad", [0, -1, 1 << 16])
def test_explicit_cap_range(bad):
    net = Network(types=(CALM,), counts=(4,), capacity=1, erasure_prob=0.0)
    with pytest.raises(ValueError, match=rf"^max_age must be in \[1, 65535\], got {bad}$"):
        aoi_cap(net, bad)
    assert aoi_cap(net, 65535) == 65535 and aoi_cap(net, 1) == 1
