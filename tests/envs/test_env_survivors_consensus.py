"""consensus_v0 through its public constructors: the ``ansi`` text, ``state()`` clipping, the
reward floor of overflowing costs, the action space and the errors' wording, each expectation
worked out by hand from a state fixed by its arguments (``x0_std=0``: every X starts at its type's
mean, and Z, the decoder's prior, with it)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from two_d_types import two_d_types

from matbp_envs.envs import consensus_v0
from matbp_envs.envs.reset import ResetNeeded
from matbp_envs.model import AgentType, make_network

pytestmark = pytest.mark.envs

NET = make_network(n_agents=6, capacity=2, erasure_prob=0.3)
TWO_D = make_network(n_agents=4, capacity=2, erasure_prob=0.2, agent_types=two_d_types())  # 2 x v1, 2 x v2


def ansi_env(network, **kw):
    return consensus_v0.parallel_env(network=network, horizon=3, render_mode="ansi", core="numpy", x0_std=0.0, **kw)


def reset_lines(env, n):
    """The ``ansi`` text right after a reset (state dimension ``n``), with the AoI and the schedule
    checked from the observations."""
    obs, infos = env.reset(seed=0)
    assert all(o[n] == 1 for o in obs.values())  # every AoI is 1 after a reset
    assert all((i["requests"], i["attempts"], i["deliveries"]) == (0, 0, 0) for i in infos.values())
    return env.render()


SCHEDULE_0 = "slot 0 schedule: requests 0, attempts 0/2, deliveries 0; AoI mean 1.00, max 1\n"


def test_ansi_text_after_a_reset():
    text = reset_lines(ansi_env(TWO_D), 2)
    # v1 starts at (1, -1), v2 at (-2, 0.5), two agents each: mu^N = (-0.5, -0.25); three decimals,
    # a sign column in a vector with a negative entry, ", " between entries
    assert text == (
        f"consensus_v0  slot 0/3  {TWO_D.describe()}  scheduler matbp\n"
        "mu^N = [-0.500, -0.250]\n"
        "  type v1         mean X [ 1.000, -1.000]  mean Z [ 1.000, -1.000]\n"
        "  type v2         mean X [-2.000,  0.500]  mean Z [-2.000,  0.500]\n" + SCHEDULE_0
    )


class Oldest:
    """A scheduler object without a ``name``: the oldest packets first."""

    def scores(self, age, rngs):
        return np.asarray(age, np.float32)


def test_ansi_names_a_scheduler_without_a_name_by_its_class():
    first = reset_lines(ansi_env(TWO_D, scheduler=Oldest()), 2).splitlines()[0]
    assert first == f"consensus_v0  slot 0/3  {TWO_D.describe()}  scheduler Oldest"


def test_ansi_wraps_a_long_vector_at_60_characters():
    # an 8-dimensional type at (-1, -1, -1, -1, -1, 1, 1, 1): entries 6 wide ("-1.000", " 1.000"), so a
    # line "[e, e, ..., e," of j entries is 8 j long and 60 characters hold 7 of them
    eye = np.eye(8)
    v8 = AgentType(
        A=0.9 * eye, B=np.full((8, 1), 0.1), C_W=eye, Q=eye, x0_mean=[-1.0] * 5 + [1.0] * 3, x0_cov=eye, name="v8"
    )
    net = make_network(n_agents=4, capacity=2, erasure_prob=0.2, agent_types=[v8])
    vec = "[-1.000, -1.000, -1.000, -1.000, -1.000,  1.000,  1.000,\n  1.000]"
    text = reset_lines(ansi_env(net), 8)
    assert text == (
        f"consensus_v0  slot 0/3  {net.describe()}  scheduler matbp\n"
        f"mu^N = {vec}\n"
        f"  type v8         mean X {vec}  mean Z {vec}\n" + SCHEDULE_0
    )


def test_ansi_leaves_out_a_type_without_agents():
    net = make_network(n_agents=6, counts=(3, 0, 3), capacity=2, erasure_prob=0.2)
    labels = [t.label for t in net.types]
    text = reset_lines(ansi_env(net, x0_mean=(1.0, 2.0, -3.0)), 1)
    assert text == (
        f"consensus_v0  slot 0/3  {net.describe()}  scheduler matbp\n"
        "mu^N = [-1.000]\n"
        f"  type {labels[0]:<10} mean X [1.000]  mean Z [1.000]\n"
        f"  type {labels[2]:<10} mean X [-3.000]  mean Z [-3.000]\n" + SCHEDULE_0
    )


def test_state_clips_x_and_z_to_z_max():
    net = make_network(n_agents=6, counts=(3, 0, 3), capacity=2, erasure_prob=0.2)
    env = consensus_v0.parallel_env(network=net, x0_mean=(10.0, 0.0, -10.0), x0_std=0.0, z_max=0.5, core="numpy")
    env.reset(seed=0)
    # per agent X, Z (both at +-10, clipped to +-0.5) and the AoI (1)
    expect = np.array([[0.5, 0.5, 1.0]] * 3 + [[-0.5, -0.5, 1.0]] * 3, np.float32).reshape(-1)
    np.testing.assert_array_equal(env.state(), expect)


def raised(exc_type, call) -> str:
    with pytest.raises(exc_type) as excinfo:
        call()
    return str(excinfo.value)


def test_calls_before_reset_name_what_was_called():
    par = consensus_v0.parallel_env(network=NET, core="numpy")
    assert raised(ResetNeeded, par.state) == "call reset() before state()"
    assert raised(ResetNeeded, par.render) == "call reset() before render()"
    aec = consensus_v0.raw_env(network=NET, core="numpy")
    assert raised(ResetNeeded, lambda: aec.step(np.zeros(1))) == "call reset() before step()"
    wrapped = consensus_v0.env(network=NET, core="numpy")
    assert raised(ResetNeeded, lambda: wrapped.step(np.zeros(1))) == "call reset() before step()"
    assert raised(ResetNeeded, wrapped.render) == "call reset() before render()"
    assert raised(ResetNeeded, wrapped.state) == "call reset() before state()"


def test_a_refused_reset_of_the_wrapped_aec_env_is_no_reset():
    wrapped = consensus_v0.env(network=NET, core="numpy")
    assert raised(TypeError, lambda: wrapped.reset(options=5)) == "options must be a dict or None, got int"
    assert raised(ResetNeeded, lambda: wrapped.step(np.zeros(1))) == "call reset() before step()"


def test_aec_errors_of_a_live_agent_and_of_an_ended_episode():
    aec = consensus_v0.raw_env(network=NET, horizon=1, core="numpy")
    aec.reset(seed=0)
    assert raised(TypeError, lambda: aec.step(None)) == (
        "agent_0 is not done: its action must be a real array of shape (1,), "
        "got None (None is for agents that are done)"
    )
    for _ in range(NET.n_agents):  # one slot: every agent acts once, then is truncated
        aec.step(np.zeros(1))
    while aec.agents:
        aec.step(None)
    assert raised(RuntimeError, lambda: aec.step(None)) == (
        "the episode ended: it was truncated at slot 1 (the horizon) and every "
        "agent has stepped out; call reset() to start a new one"
    )


def zeros(agents):
    return {a: np.zeros(1) for a in agents}


def test_step_names_missing_and_unexpected_agents():
    env = consensus_v0.parallel_env(network=NET, core="numpy")
    env.reset(seed=0)
    agents = list(env.agents)
    head = "actions must have exactly one entry per live agent; missing "
    assert raised(ValueError, lambda: env.step([1])) == "actions must be a dict agent -> action, got list"
    # as many entries as agents, one of them under a wrong name
    swapped = zeros(agents[:5]) | {"ghost": np.zeros(1)}
    assert raised(ValueError, lambda: env.step(swapped)) == head + "['agent_5'], unexpected ['ghost']"
    # five missing are all listed; of six, the first five and "..."
    five = ", ".join(f"'agent_{i}'" for i in range(1, 6))
    assert raised(ValueError, lambda: env.step(zeros(agents[:1]))) == head + f"[{five}], unexpected []"
    first_five = ", ".join(f"'agent_{i}'" for i in range(5))
    assert raised(ValueError, lambda: env.step({})) == head + f"[{first_five}]..., unexpected []"


def test_integer_actions_act_as_the_same_floats():
    env_int, env_float = (consensus_v0.parallel_env(network=NET, core="numpy") for _ in range(2))
    env_int.reset(seed=3)
    env_float.reset(seed=3)
    for k in range(3):
        out_int = env_int.step({a: np.array([k - 1]) for a in env_int.agents})
        out_float = env_float.step({a: np.array([float(k - 1)]) for a in env_float.agents})
        assert out_int[1] == out_float[1]  # the rewards
        assert all(np.array_equal(out_int[0][a], out_float[0][a]) for a in out_int[0])


def test_rewards_are_floored_when_costs_overflow():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy's overflow warnings on the way
        # agents at +-1e151: costs of 1e302 and more, finite but below the floor of -1e300
        env = consensus_v0.parallel_env(network=NET, x0_mean=(1e151, -1e151, 0.0), x0_std=0.0, core="numpy")
        env.reset(seed=0)
        _, rew, *_ = env.step(zeros(env.agents))
        assert [rew[f"agent_{i}"] for i in range(4)] == [-1e300] * 4
        # 2-dimensional agents at +-(1e200, 1e200), Q with a negative off-diagonal entry: the cost
        # d^T Q d sums inf (d_i^2) and -inf (d_1 d_2), which is NaN
        q = [[1.0, -0.5], [-0.5, 1.0]]
        v1, v2 = two_d_types()
        types = [v1.replace(Q=q, x0_mean=[1e200, 1e200]), v2.replace(Q=q, x0_mean=[-1e200, -1e200])]
        net = make_network(n_agents=4, capacity=2, erasure_prob=0.2, agent_types=types)
        env = consensus_v0.parallel_env(network=net, x0_std=0.0, core="numpy")
        env.reset(seed=0)
        _, rew, *_ = env.step(zeros(env.agents))
        assert list(rew.values()) == [-1e300] * 4


def test_bad_bounds_and_horizons_are_named():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused with its own error, no overflow warning first
        assert raised(ValueError, lambda: consensus_v0.parallel_env(network=NET, u_max=1e300)) == (
            "u_max must be a positive finite float32 number, got 1e+300"
        )
    assert raised(ValueError, lambda: consensus_v0.parallel_env(network=NET, horizon=0)) == (
        "horizon must be >= 1, got 0"
    )
    assert raised(ValueError, lambda: consensus_v0.parallel_env(network=NET, horizon=3, max_cycles=4)) == (
        "horizon=3 and max_cycles=4 name the same thing (steps per episode): give one of them"
    )


def test_action_space_is_u_max_on_each_control():
    env = consensus_v0.parallel_env(network=NET, u_max=5.0, core="numpy")
    assert env.action_space("agent_0") == gym.spaces.Box(-5.0, 5.0, (1,), np.float32)
    eye = np.eye(2)
    two_controls = AgentType(A=0.9 * eye, B=eye, C_W=eye, Q=eye, R=eye, x0_cov=eye, name="u2")
    net = make_network(n_agents=4, capacity=2, erasure_prob=0.2, agent_types=[two_controls])
    env = consensus_v0.parallel_env(network=net, core="numpy")
    assert env.action_space("agent_0").shape == (2,)


def test_step_errors_of_the_parallel_env():
    env = consensus_v0.parallel_env(network=NET, horizon=1, core="numpy")
    assert raised(ResetNeeded, lambda: env.step({})) == "call reset() before step()"
    env.reset(seed=0)
    actions = zeros(env.agents)
    actions["agent_2"] = np.array([np.nan])
    assert raised(ValueError, lambda: env.step(actions)) == "actions must be finite; NaN or inf for ['agent_2']"
    every = {a: np.array([np.inf]) for a in env.agents}
    assert raised(ValueError, lambda: env.step(every)) == (
        "actions must be finite; NaN or inf for ['agent_0', 'agent_1', 'agent_2', 'agent_3', 'agent_4']"
    )
    env.step(zeros(env.agents))  # the one slot: every agent is truncated
    assert raised(RuntimeError, lambda: env.step({})) == (
        "the episode ended: it was truncated at slot 1 (the horizon); call reset() to start a new one"
    )
