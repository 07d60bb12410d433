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
