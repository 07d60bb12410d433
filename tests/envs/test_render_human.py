"""``render_mode="human"``: the matplotlib window of :func:`show_frame` and of ``consensus_v0``.

No window opens: matplotlib runs on Agg and the pyplot functions that ``show_frame`` calls are
replaced by fakes that record each call, so the tests read what would have been shown where.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from matbp_envs.envs import consensus_v0  # noqa: E402
from matbp_envs.envs.rendering import show_frame  # noqa: E402
from matbp_envs.model import make_network  # noqa: E402

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.3)


class FakePyplot:
    """The pyplot calls of a window, recorded as (name, args, kwargs) in ``calls``."""

    def __init__(self):
        self.calls = []
        self.open = set()  # numbers of the open figures
        self.figures = []

    def record(self, name, *args, **kwargs):
        self.calls.append((name, args, kwargs))

    def names(self):
        return [c[0] for c in self.calls]

    def subplots(self, *args, **kwargs):
        self.record("subplots", *args, **kwargs)
        fig = FakeFigure(self, number=len(self.figures) + 1)
        self.figures.append(fig)
        self.open.add(fig.number)
        return fig, FakeAxes(self)

    def fignum_exists(self, num):
        self.record("fignum_exists", num)
        return num in self.open

    def show(self, *args, **kwargs):
        self.record("show", *args, **kwargs)

    def pause(self, *args, **kwargs):
        self.record("pause", *args, **kwargs)

    def close(self, *args, **kwargs):
        self.record("close", *args, **kwargs)
        for fig in args:
            self.open.discard(fig.number)


class FakeFigure:
    def __init__(self, plt_, number):
        self.number = number
        self.canvas = FakeCanvas(plt_, number)


class FakeCanvas:
    def __init__(self, plt_, number):
        self.plt, self.number = plt_, number

    def draw_idle(self):
        self.plt.record("draw_idle", self.number)


class FakeAxes:
    def __init__(self, plt_):
        self.plt = plt_

    def set_axis_off(self):
        self.plt.record("set_axis_off")

    def imshow(self, data, *args, **kwargs):
        self.plt.record("imshow", data, *args, **kwargs)
        return FakeImage(self.plt)


class FakeImage:
    def __init__(self, plt_):
        self.plt = plt_

    def set_data(self, data):
        self.plt.record("set_data", data)


@pytest.fixture
def fake_plt(monkeypatch):
    fake = FakePyplot()
    for name in ("subplots", "fignum_exists", "show", "pause", "close"):
        monkeypatch.setattr(plt, name, getattr(fake, name))
    return fake


def set_screen(monkeypatch, display=None, wayland=None, platform="linux"):
    """The environment of a machine with an X display, a Wayland one, or none, on ``platform``."""
    for var, value in (("DISPLAY", display), ("WAYLAND_DISPLAY", wayland)):
        if value is None:
            monkeypatch.delenv(var, raising=False)
        else:
            monkeypatch.setenv(var, value)
    monkeypatch.setattr(sys, "platform", platform)


def frame(value):
    return np.full((4, 5, 3), value, np.uint8)


def assert_opened(calls, title, img, number=1):
    """The calls of a new window: a figure titled ``title``, no axes, ``img`` shown, not blocking."""
    (name, args, kwargs), *rest = calls
    assert (name, args, kwargs) == ("subplots", (), {"num": title})
    assert rest[0] == ("set_axis_off", (), {})
    name, args, kwargs = rest[1]
    assert name == "imshow" and len(args) == 1 and args[0] is img and kwargs == {}
    assert rest[2] == ("show", (), {"block": False}) and rest[2][2]["block"] is False
    assert rest[3:] == [("draw_idle", (number,), {}), ("pause", (0.001,), {})]


def test_no_display_no_window(monkeypatch, fake_plt):
    set_screen(monkeypatch)
    state = {}
    assert show_frame(frame(1), "win", state) is None
    assert fake_plt.calls == [] and state == {}


@pytest.mark.parametrize(
    "screen",
    [{"display": ":0"}, {"wayland": "wayland-0"}, {"platform": "darwin"}, {"platform": "win32"}],
    ids=["x11", "wayland", "macos", "windows"],
)
def test_a_screen_opens_one_window_with_the_frame(monkeypatch, fake_plt, screen):
    set_screen(monkeypatch, **screen)
    state = {}
    img = frame(7)
    show_frame(img, "my title", state)
    assert_opened(fake_plt.calls, "my title", img)
    assert set(state) == {"figure", "image"} and state["figure"] is fake_plt.figures[0]


def test_the_next_frame_goes_to_the_same_window(monkeypatch, fake_plt):
    set_screen(monkeypatch, display=":1")
    state = {}
    show_frame(frame(1), "w", state)
    figure, image = state["figure"], state["image"]
    fake_plt.calls.clear()
    second, third = frame(2), frame(3)
    show_frame(second, "w", state)
    show_frame(third, "w", state)
    assert [c[0] for c in fake_plt.calls] == ["fignum_exists", "set_data", "draw_idle", "pause"] * 2
    assert fake_plt.calls[0] == ("fignum_exists", (1,), {})
    assert fake_plt.calls[1][1][0] is second and fake_plt.calls[5][1][0] is third
    assert fake_plt.calls[2] == ("draw_idle", (1,), {}) and fake_plt.calls[3] == ("pause", (0.001,), {})
    assert state["figure"] is figure and state["image"] is image and len(fake_plt.figures) == 1


def test_a_window_closed_by_hand_is_opened_again(monkeypatch, fake_plt):
    set_screen(monkeypatch, display=":0")
    state = {}
    show_frame(frame(1), "w", state)
    fake_plt.open.clear()  # the user closed the window
    fake_plt.calls.clear()
    img = frame(2)
    show_frame(img, "w", state)
    assert fake_plt.calls[0] == ("fignum_exists", (1,), {})
    assert_opened(fake_plt.calls[1:], "w", img, number=2)
    assert state["figure"] is fake_plt.figures[1]


def test_without_matplotlib_the_error_says_what_to_install(monkeypatch):
    set_screen(monkeypatch, display=":0")
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)  # import matplotlib.pyplot fails
    with pytest.raises(ImportError) as excinfo:
        show_frame(frame(1), "w", {})
    assert str(excinfo.value) == "render_mode='human' needs matplotlib: pip install 'matbp-envs[plot]'"
    assert isinstance(excinfo.value.__cause__, ImportError)


def test_consensus_human_mode_shows_its_frames_and_close_shuts_the_window(monkeypatch, fake_plt):
    set_screen(monkeypatch, display=":0")
    env = consensus_v0.parallel_env(network=NET, horizon=3, render_mode="human", core="numpy")
    twin = consensus_v0.parallel_env(network=NET, horizon=3, render_mode="rgb_array", core="numpy")
    env.reset(seed=4)
    twin.reset(seed=4)
    assert fake_plt.names() == ["subplots", "set_axis_off", "imshow", "show", "draw_idle", "pause"]
    assert fake_plt.calls[0][2] == {"num": "consensus_v0"}
    assert np.array_equal(fake_plt.calls[2][1][0], twin.render())
    fake_plt.calls.clear()
    actions = {a: np.full(1, 0.5, np.float32) for a in env.agents}
    env.step(actions)
    twin.step(actions)
    assert fake_plt.names() == ["fignum_exists", "set_data", "draw_idle", "pause"]
    assert np.array_equal(fake_plt.calls[1][1][0], twin.render())
    fake_plt.calls.clear()
    assert env.render() is None and fake_plt.names() == ["fignum_exists", "set_data", "draw_idle", "pause"]
    fake_plt.calls.clear()
    env.close()
    assert fake_plt.calls == [("close", (fake_plt.figures[0],), {})]
    env.close()  # nothing left to close
    assert len(fake_plt.calls) == 1
    env.reset(seed=4)  # a new window after close
    assert fake_plt.names()[1:] == ["subplots", "set_axis_off", "imshow", "show", "draw_idle", "pause"]
    assert len(fake_plt.figures) == 2
