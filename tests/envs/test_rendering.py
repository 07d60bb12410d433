"""The consensus frame's pixels at places worked out by hand from its documented layout.

``ConsensusFrame`` (300 x 640): the histogram of X over columns 40-299 in 40 bins, the scatter
of AoI against log10 |X - Z| over columns 360-619, both over rows 30-235 (the floor at row 236).
The inputs are chosen so that every position is an exact or clearly-rounded number.
"""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs.envs import consensus_v0
from matbp_envs.envs.rendering import (
    BACKGROUND,
    INK,
    PANEL,
    ConsensusFrame,
    draw_text,
    font_text,
    text_width,
    type_colours,
)
from matbp_envs.model import make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.2)  # types 0, 0, 1, 1, 2, 2
C = type_colours(3)

# agent: X, |X - Z|, AoI
X = np.array([0.0, 0.0, 0.0, 10.5, 20.0, 40.0])
ERR = np.array([0.0, 0.01, 0.1, 1.0, 10.0, 1000.0])
AGE = np.array([0, 4, 8, 20, 3, 7])


def frame_of(x=X, err=ERR, age=AGE, k=3, deliveries=2, cost=1.5, horizon=9):
    frame = ConsensusFrame(NET, max_age=50, horizon=horizon)
    return frame.draw(x[:, None], (x - err)[:, None], age, k, deliveries, cost)


def is_colour(img, rows, cols, colour):
    return bool(np.all(img[rows, cols] == np.asarray(colour, np.uint8)))


def text_drawn(img, x, y, text, scale):
    """The text's pixels (and only those, in its box) are ink at (x, y)."""
    ref = np.zeros_like(img)
    draw_text(ref, x, y, text, (1, 1, 1), scale)
    rows, cols = np.nonzero(ref[..., 0])
    return rows.size > 0 and np.all(img[rows, cols] == np.asarray(INK, np.uint8))


def test_frame_shape_and_untouched_background():
    img = frame_of()
    assert img.shape == (300, 640, 3) and img.dtype == np.uint8
    assert is_colour(img, slice(0, 10), slice(0, 640), BACKGROUND)  # above the titles
    assert is_colour(img, slice(30, 236), slice(302, 330), BACKGROUND)  # between the panels
    assert is_colour(img, slice(30, 237), 39, INK) and is_colour(img, 236, slice(39, 300), INK)  # axes
    assert is_colour(img, slice(30, 237), 359, INK) and is_colour(img, 236, slice(359, 620), INK)


def test_histogram_bars_stacked_by_type():
    img = frame_of()
    # lo 0, hi 40: bin b holds [b, b + 1), x = 40 in the last bin; bin b spans the columns
    # 40 + rint(6.5 b) to 40 + rint(6.5 (b + 1)) - 1 (exclusive); the tallest stack (3 agents) is
    # 202 pixels, so one agent is round(202 / 3) = 67 pixels and two are round(404 / 3) = 135
    # bin 0: two agents of type 0, one of type 1
    assert is_colour(img, slice(101, 236), slice(40, 45), C[0])
    assert is_colour(img, slice(34, 101), slice(40, 45), C[1])
    assert is_colour(img, slice(30, 34), slice(40, 45), PANEL)
    assert is_colour(img, slice(30, 236), 45, PANEL)  # the blank column between bins
    # x = 10.5 (type 1) in bin 10, columns 105-110; x = 20 (type 2) in bin 20, columns 170-174
    assert is_colour(img, slice(169, 236), slice(105, 111), C[1])
    assert is_colour(img, slice(30, 169), slice(105, 111), PANEL)
    assert is_colour(img, slice(169, 236), slice(170, 175), C[2])
    assert is_colour(img, slice(30, 169), slice(170, 175), PANEL)
    # x = 40 = hi (type 2) in the last bin, columns 294-298
    assert is_colour(img, slice(169, 236), slice(294, 299), C[2])
    assert is_colour(img, slice(30, 236), 299, PANEL)
    # an empty bin stays blank
    assert is_colour(img, slice(30, 236), slice(47, 52), PANEL)


def test_mean_line_and_range_labels():
    img = frame_of()
    # mean 70.5 / 6 = 11.75: column round(40 + 11.75 / 40 * 260) = 116
    assert is_colour(img, slice(30, 236), 116, INK)
    assert is_colour(img, slice(30, 236), 115, PANEL) and is_colour(img, slice(40, 236), 117, PANEL)
    assert text_drawn(img, 119, 33, "MU", 1)
    assert text_drawn(img, 40, 240, "0", 1)
    assert text_drawn(img, 300 - text_width("40"), 240, "40", 1)


def test_scatter_dots_at_age_and_log_error():
    img = frame_of()
    # x: 360 + rint(AoI / 20 * 257) (the oldest agent, 20, at the right end)
    # y: 233 - rint((log10 err + 2) / 5 * 202) (log10 err from -2 to 3); err 0 on the floor
    for i, (px, py) in enumerate([(360, 233), (411, 233), (463, 193), (617, 152), (399, 112), (450, 31)]):
        colour = C[NET.type_index[i]]
        assert is_colour(img, slice(py, py + 2), slice(px, px + 2), colour), i
        assert is_colour(img, py + 2, slice(px, px + 2), PANEL) or py + 2 == 235, i
        assert is_colour(img, slice(py, py + 2), px + 2, PANEL), i
    # nothing else of a type colour in the scatter panel
    panel = img[30:236, 360:620]
    coloured = np.zeros(panel.shape[:2], bool)
    for c in C:
        coloured |= np.all(panel == c, axis=-1)
    assert coloured.sum() == 6 * 4
    # the error axis labels: 1000 at the top, 0.01 at the bottom (the font has no "+")
    for value, y in ((1000.0, 30), (0.01, 231)):
        label = font_text(f"{value:.2g}")
        assert text_drawn(img, 356 - text_width(label), y, label, 1), label
    assert text_drawn(img, 620 - text_width("20"), 240, "20", 1)


def test_status_line_and_legend():
    img = frame_of(k=3, deliveries=2, cost=1.5, horizon=9)
    assert text_drawn(img, 360, 286, "SLOT 3/9  DELIV 2/2  COST 1.5", 1)
    no_cost = frame_of(cost=None)
    assert text_drawn(no_cost, 360, 286, "SLOT 3/9  DELIV 2/2", 1)
    assert is_colour(no_cost, slice(286, 291), slice(360 + text_width("SLOT 3/9  DELIV 2/2") + 1, 620), BACKGROUND)
    x = 40
    for t, label in enumerate(NET.types):
        label = font_text(label.label)
        assert is_colour(img, slice(284, 294), slice(x, x + 10), C[t]), t
        assert text_drawn(img, x + 14, 284, label, 2), label
        x += 24 + text_width(label, 2)


def test_degenerate_inputs_widen_the_ranges():
    # every X equal (lo - 1, hi + 1) and every error 0 (all on the floor); ages 0: AoI axis to 10
    x = np.full(6, 2.0)
    img = frame_of(x=x, err=np.zeros(6), age=np.zeros(6, np.int64))
    # x = 2 in [1, 3]: bin 20, columns 170-174, all six agents: 202 pixels, stacked by type;
    # the mean line at column 40 + 260 / 2 = 170 is drawn over it
    assert is_colour(img, slice(169, 236), slice(171, 175), C[0])
    assert is_colour(img, slice(101, 169), slice(171, 175), C[1])
    assert is_colour(img, slice(38, 101), slice(171, 175), C[2])  # "MU" over rows 33-37
    assert is_colour(img, slice(34, 38), 171, C[2]) and is_colour(img, slice(30, 33), slice(171, 175), PANEL)
    assert is_colour(img, slice(30, 236), 169, PANEL) and is_colour(img, slice(40, 236), 175, PANEL)
    assert is_colour(img, slice(30, 236), 170, INK)
    assert text_drawn(img, 40, 240, "1", 1) and text_drawn(img, 300 - text_width("3"), 240, "3", 1)
    assert text_drawn(img, 620 - text_width("10"), 240, "10", 1)
    assert is_colour(img, slice(233, 235), slice(360, 362), C[2])  # the last agent drawn on top


def test_the_envs_frame_is_the_frame_of_its_state():
    env = consensus_v0.parallel_env(network=NET, horizon=4, render_mode="rgb_array")
    env.reset(seed=1)
    frame = ConsensusFrame(NET, env.max_age, 4)
    s = env.core_state
    assert np.array_equal(env.render(), frame.draw(s.X[0], s.Z[0], s.age[0], 0, int(s.outcome.deliveries[0]), None))
    _, rew, *_ = env.step({a: np.ones(1, np.float32) for a in env.agents})
    cost = -float(np.mean(list(rew.values())))
    s = env.core_state
    img = env.render()
    assert np.array_equal(img, frame.draw(s.X[0], s.Z[0], s.age[0], 1, int(s.outcome.deliveries[0]), cost))
    assert text_drawn(img, 360, 286, f"SLOT 1/4  DELIV {int(s.outcome.deliveries[0])}/2", 1)
