"""Pixels of the two ``rgb_array`` frames at places worked out by hand from their documented
layouts (``ConsensusFrame``: 300 x 640, plots over rows 30-235 with the floor at row 236, the
histogram over columns 40-299, the scatter over 360-619; ``SchedulingFrame``: 256 x 640 for a
few agents, 8-pixel margins): titles, axis labels, line ends, the legend, the ranges of
degenerate inputs, and the header of the scheduling frame."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs.envs.rendering import (
    BACKGROUND,
    GRID,
    INK,
    PANEL,
    ConsensusFrame,
    SchedulingFrame,
    draw_text,
    font_text,
    text_width,
    type_colours,
)
from matbp_envs.model import make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.2)  # types 0, 0, 1, 1, 2, 2
C = type_colours(3)


def consensus(x, err, age, network=NET):
    frame = ConsensusFrame(network, max_age=50, horizon=9)
    x = np.asarray(x, float)
    return frame.draw(x[:, None], (x - np.asarray(err, float))[:, None], np.asarray(age), 3, 2, None)


def is_colour(img, rows, cols, colour):
    return bool(np.all(img[rows, cols] == np.asarray(colour, np.uint8)))


def text_exact(img, x, y, text, scale):
    """Within ``text``'s box at (x, y) and a pixel around it, the ink is exactly ``text``'s
    pixels at ``scale`` (so a shifted, rescaled, recoloured or other text fails)."""
    ref = np.zeros(img.shape[:2], bool)
    draw_text(ref, x, y, text, True, scale)
    r0, r1 = max(y - 1, 0), min(y + 5 * scale + 1, img.shape[0])
    c0, c1 = max(x - 1, 0), min(x + text_width(text, scale) + 1, img.shape[1])
    ink = np.all(img[r0:r1, c0:c1] == np.asarray(INK, np.uint8), axis=-1)
    return ref.any() and np.array_equal(ink, ref[r0:r1, c0:c1])


X, ERR, AGE = [0.0, 0.0, 0.0, 10.5, 20.0, 40.0], [0.0, 0.01, 0.1, 1.0, 10.0, 1000.0], [0, 4, 8, 20, 3, 7]


def test_consensus_frame_keeps_its_arguments():
    frame = ConsensusFrame(NET, max_age=50, horizon=9)
    assert (frame.max_age, frame.horizon, frame.capacity, frame.n_types) == (50, 9, 2, 3)


def test_consensus_titles_and_the_zero_of_the_aoi_axis():
    img = consensus(X, ERR, AGE)
    # titles at scale 2, 16 pixels above the plots; "0" at the left end of the AoI axis, 4 below the floor
    assert text_exact(img, 40, 14, "X PER AGENT", 2)
    assert text_exact(img, 360, 14, "AOI AGAINST ERROR X - Z", 2)
    assert text_exact(img, 360, 240, "0", 1)


def test_consensus_axes_end_at_the_floor_and_the_panel():
    img = consensus(X, ERR, AGE)
    for x0 in (40, 360):
        assert is_colour(img, slice(30, 237), x0 - 1, INK) and is_colour(img, 237, x0 - 1, BACKGROUND)
        assert is_colour(img, 236, slice(x0 - 1, x0 + 260), INK) and is_colour(img, 236, x0 - 2, BACKGROUND)


def test_consensus_legend_squares_are_10_pixels():
    img = consensus(X, ERR, AGE)
    assert is_colour(img, slice(284, 294), slice(40, 50), C[0])
    assert is_colour(img, 294, slice(40, 50), BACKGROUND) and is_colour(img, slice(284, 294), 50, BACKGROUND)


def test_consensus_a_bin_of_one_agent_is_full_height():
    # X 0, 8, ..., 40 over [0, 40]: one agent per bin, so each bar is the full 202 pixels (rows 34-235)
    img = consensus([0.0, 8.0, 16.0, 24.0, 32.0, 40.0], ERR, AGE)
    assert is_colour(img, slice(34, 236), slice(40, 45), C[0])  # bin 0, agent 0
    assert is_colour(img, slice(30, 34), slice(40, 45), PANEL)


def test_consensus_mean_line_next_to_the_right_edge():
    # 599 agents at 1 and one at 0: mu = 599 / 600, column round(40 + 260 mu) = 300, kept at 299,
    # the plot's last column; column 300 (between the plots) stays blank
    net = make_network(n_agents=600, capacity=100, erasure_prob=0.2)
    x = np.ones(600)
    x[0] = 0.0
    img = consensus(x, np.full(600, 0.1), np.zeros(600, np.int64), network=net)
    assert is_colour(img, slice(30, 236), 299, INK)
    assert is_colour(img, slice(30, 236), 300, BACKGROUND)


def error_labels(img, top, bottom):
    for value, y in ((top, 30), (bottom, 231)):
        label = font_text(f"{value:.2g}")
        assert text_exact(img, 356 - text_width(label), y, label, 1), label


def test_consensus_error_axis_without_a_positive_error():
    # every agent just delivered (error 0): log10 error axis from 0 to 1, labels 10 and 1
    img = consensus(X, np.zeros(6), AGE)
    error_labels(img, 10, 1)


def test_consensus_error_axis_of_one_error_value_is_widened_by_one_decade_each_way():
    # every error 0.1 (X 0, Z -0.1, so exactly; log10 = -1): the axis spans -2 to 0, labels 1 and 0.01, every dot halfway up:
    # row 233 - rint(202 / 2) = 132; AoI 0, 5, 10, 10, 20, 20 of the oldest 20 at columns
    # 360 + rint(AoI / 20 * 257)
    age = np.array([0, 5, 10, 10, 20, 20])
    img = consensus(np.zeros(6), np.full(6, 0.1), age)
    error_labels(img, 1, 0.01)
    for i, px in enumerate([360, 424, 488, 488, 617, 617]):
        assert is_colour(img, slice(132, 134), slice(px, px + 2), C[NET.type_index[i]]), i


SCHED = make_network(n_agents=6, capacity=2, erasure_prob=0.2)


def test_scheduling_frame_header():
    frame = SchedulingFrame(SCHED, max_age=50, horizon=9)
    sent = np.array([True, False, True, False, False, False])
    delivered = np.array([True, False, False, False, False, False])
    img = frame.draw(3, np.array([0, 1, 2, 3, 4, 5]), sent=sent, delivered=delivered)
    assert img.shape == (256, 640, 3)
    # the slot at the left margin, the slot's counts flush with the plot's right end (640 - 8), 6 from the top
    assert text_exact(img, 8, 6, "SLOT 3/9", 2)
    right = "SENT 2/2  DELIVERED 1"
    assert text_exact(img, 632 - text_width(right, 2), 6, right, 2)


@pytest.mark.parametrize("name", ["sent", "delivered"])
def test_scheduling_frame_names_a_bad_mask(name):
    frame = SchedulingFrame(SCHED, max_age=50, horizon=9)
    with pytest.raises(ValueError) as excinfo:
        frame.draw(0, np.zeros(6, np.int64), **{name: np.zeros(5, bool)})
    assert str(excinfo.value) == f"{name} must be a boolean array of shape (6,), got bool (5,)"


# -- the scheduling frame's layout: 640 columns for up to a few hundred agents; the plot spans
# columns 56-631 (x0 = 56 after the label column, x1 = 640 - 8); the AoI panel rows 28-177 with the
# floor at 178, the type strip rows 179-181, SENT / DELIV / CAP labels at rows 186 / 200 / 216, the
# capacity bar rows 216-227 in a box, the legend at row 236. Agent bars: up to 24 columns per agent
# (a blank one between bars of 3 or more), 6 more between types.


def sched_frame(counts, capacity, max_age=50):
    net = make_network(n_agents=sum(counts), counts=counts, capacity=capacity, erasure_prob=0.2)
    frame = SchedulingFrame(net, max_age=max_age, horizon=9)
    return net, frame, frame.draw(0, np.zeros(net.n_agents, np.int64))


def test_scheduling_frame_bars_of_six_agents():
    # 24 columns per agent (room 640 - 56 - 8 - 2 gaps of 6 = 564 for 6 agents), bars 23 wide
    net, frame, img = sched_frame((2, 2, 2), 2)
    assert frame.bar_width == 23
    np.testing.assert_array_equal(frame.agent_x, [56, 80, 110, 134, 164, 188])
    # the type strip: each bar's columns in its type's colour, the blank columns white
    strip = slice(179, 182)
    for i, x in enumerate(frame.agent_x):
        assert is_colour(img, strip, slice(x, x + 23), C[net.type_index[i]]), i
    for blank in (55, 79, 103, 109, 133, 157, 163, 187, 211):
        assert is_colour(img, strip, blank, BACKGROUND), blank
    assert is_colour(img, strip, slice(212, 640), BACKGROUND)


def test_scheduling_frame_bar_width_where_the_room_is_short():
    # 95 agents (47, 47, 1): 564 // 95 = 5 columns each (6 would need 570), bars 4 wide; the last
    # agent after two gaps: 56 + 5 * 94 + 12
    _, frame, _ = sched_frame((47, 47, 1), 2)
    assert frame.bar_width == 4 and frame.agent_x[-1] == 538 and frame.agent_x[47] == 56 + 5 * 47 + 6
    # 150 agents: 564 // 150 = 3 columns each, bars 2 wide (a blank column from 3 on)
    _, frame, _ = sched_frame((50, 50, 50), 2)
    assert frame.bar_width == 2 and frame.agent_x[-1] == 56 + 3 * 149 + 12


def test_scheduling_frame_capacity_bar_segments():
    # C = 2: one white column at 56 + 576 / 2 = 344 cuts the empty (grey) bar in two
    _, _, img = sched_frame((2, 2, 2), 2)
    cap = slice(216, 228)
    assert is_colour(img, cap, 344, BACKGROUND)
    assert is_colour(img, cap, slice(56, 344), PANEL) and is_colour(img, cap, slice(345, 632), PANEL)
    # C = 96: 576 columns give each segment exactly 6, so the cuts are at 56 + 6 k
    _, _, img = sched_frame((50, 50, 50), 96)
    cuts = np.arange(62, 632, 6)
    assert is_colour(img, cap, cuts, BACKGROUND)
    assert is_colour(img, cap, np.setdiff1d(np.arange(56, 632), cuts), PANEL)
    # C = 97: fewer than 6 columns a segment, so no cut at all
    _, _, img = sched_frame((50, 50, 50), 97)
    assert is_colour(img, cap, slice(56, 632), PANEL)


def test_scheduling_frame_boxes_and_axes():
    _, _, img = sched_frame((2, 2, 2), 2)
    # the AoI axes: column 55 from row 28 to the floor, the floor row 178 from column 55 to 631
    assert is_colour(img, slice(28, 179), 55, INK) and is_colour(img, 179, 55, BACKGROUND)
    assert is_colour(img, 178, slice(55, 632), INK) and is_colour(img, 178, 54, BACKGROUND)
    assert is_colour(img, slice(28, 179), 54, BACKGROUND)
    # the capacity bar's box: rows 215 and 228, columns 55 and 632
    for row in (215, 228):
        assert is_colour(img, row, slice(55, 633), INK), row
    assert is_colour(img, slice(215, 229), 55, INK) and is_colour(img, slice(215, 229), 632, INK)
    assert is_colour(img, 214, slice(54, 634), BACKGROUND) and is_colour(img, 229, slice(54, 634), BACKGROUND)
    assert is_colour(img, slice(216, 228), 54, BACKGROUND) and is_colour(img, slice(216, 228), 633, BACKGROUND)


def test_scheduling_frame_texts():
    net, frame, _ = sched_frame((2, 2, 2), 2)
    img = frame.draw(0, np.zeros(6, np.int64), cost=12.5)
    assert text_exact(img, 62, 32, "AOI PER AGENT (LOG SCALE)", 2)
    for label, row in (("SENT", 186), ("DELIV", 200), ("CAP", 216)):
        assert text_exact(img, 8, row, label, 2), label
    # the legend: 10-pixel squares, each label 14 to the right, 16 before the next square
    x = 56
    for t, kind in enumerate(net.types):
        label = font_text(kind.label)
        assert is_colour(img, slice(236, 246), slice(x, x + 10), C[t]), t
        assert text_exact(img, x + 14, 236, label, 2), label
        x += 26 + text_width(label, 2)
    assert text_exact(img, 632 - text_width("COST 12.5", 2), 236, "COST 12.5", 2)


def test_scheduling_frame_aoi_grid_and_labels():
    # max_age 50: lines at tau = 50, 1, 10, rows 178 - rint(150 ln(1 + tau) / ln 51) = 28, 152, 87;
    # labels centred on them (5 rows up), kept inside the panel (row 28 at the top), right-aligned at 52
    _, _, img = sched_frame((2, 2, 2), 2, max_age=50)
    for row in (152, 87):
        assert is_colour(img, row, slice(56, 632), GRID), row
    for tau, y in ((50, 28), (1, 147), (10, 82)):
        assert text_exact(img, 52 - text_width(str(tau), 2), y, str(tau), 2), tau


def test_scheduling_frame_skips_a_label_too_close_to_another():
    # max_age 105: 100 at row 178 - 148 = 30, its label (row 25, kept at 28) would cover 105's: only the line
    _, _, img = sched_frame((2, 2, 2), 2, max_age=105)
    assert is_colour(img, 30, slice(56, 632), GRID)
    assert text_exact(img, 52 - text_width("105", 2), 28, "105", 2)
    # max_age 165: 100's label would be at row 38, exactly 10 below 165's; labels need more than 10
    _, _, img = sched_frame((2, 2, 2), 2, max_age=165)
    assert text_exact(img, 52 - text_width("165", 2), 28, "165", 2)
    assert not np.any(np.all(img[38:49, 20:53] == np.asarray(INK, np.uint8), axis=-1))
    # max_age 12: 10's label 5 rows below 12's is left out too
    _, _, img = sched_frame((2, 2, 2), 2, max_age=12)
    assert text_exact(img, 52 - text_width("12", 2), 28, "12", 2)
    assert not np.any(np.all(img[38:44, 20:53] == np.asarray(INK, np.uint8), axis=-1))


def test_scheduling_legend_squares_stand_apart_from_their_labels():
    net, _, img = sched_frame((2, 2, 2), 2)
    x = 56
    for kind in net.types:
        # 10 columns of colour, then 4 white ones before the label
        assert is_colour(img, slice(236, 246), slice(x + 10, x + 14), BACKGROUND), kind.label
        x += 26 + text_width(font_text(kind.label), 2)


def test_text_width_counts_one_blank_column_between_glyphs():
    # glyphs 3 wide with one blank column between them
    assert text_width("") == 0 and text_width("A") == 3
    assert text_width("AB") == 7 and text_width("AB", 2) == 14


def test_draw_text_names_what_the_font_lacks():
    img = np.zeros((10, 10, 3), np.uint8)
    with pytest.raises(ValueError) as excinfo:
        draw_text(img, 0, 0, "a+b", INK)
    assert str(excinfo.value) == "text has characters the font lacks: ['+']; allowed are digits, A-Z and ' ./:=-%()'"


# "AB" at scale 2 is 14 x 10 pixels: just past an edge of the 20 x 20 image (x or y = -20, 25) a
# slice of it would be counted from the far edge
@pytest.mark.parametrize("x, y", [(-100, 2), (-20, 2), (2, -15), (25, 2), (2, 25), (50, 50), (-20, -15)])
def test_draw_text_entirely_outside_the_image_draws_nothing(x, y):
    img = np.zeros((20, 20, 3), np.uint8)
    draw_text(img, x, y, "AB", INK, 2)
    assert not img.any()
