"""The problems' frozen specs: checked once, the AoI cap resolved once, JSON that round-trips, and
every face (env, vector env, game, harness, sidecar) built from a spec as from its keywords."""

from __future__ import annotations

import dataclasses
import json

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs.envs import consensus_v0
from matbp_envs.envs.consensus_vector import ConsensusVectorEnv
from matbp_envs.envs.scheduling_v0 import SchedulingEnv
from matbp_envs.envs.scheduling_vector import SchedulingVectorEnv
from matbp_envs.envs.spec import ConsensusSpec, SchedulingSpec, spec_from_dict
from matbp_envs.evaluation.harness import evaluate_consensus, evaluate_scheduling
from matbp_envs.evaluation.store import RunStore
from matbp_envs.integrations.artifacts import read_artifact, sidecar_env, spec_from_sidecar, write_artifact
from matbp_envs.model import AgentType, make_network

NET = make_network(n_agents=8, capacity=2, erasure_prob=0.3)


def _direct_cost(a: float, c_w: float, tau: int) -> float:
    """c(tau) = tau * sum_{l=1..tau} a^{2(l-1)} c_w for a scalar type, summed term by term."""
    return tau * sum(a ** (2 * (l - 1)) * c_w for l in range(1, tau + 1))


def test_the_default_cap_is_resolved_once_to_the_largest_age_of_bounded_cost():
    # one unstable scalar type: the cost passes 1e100 well before tau = 1000
    net = make_network(n_agents=4, capacity=1, agent_types=[AgentType(A=1.5, B=1.0, C_W=1.0)])
    spec = SchedulingSpec(net)
    cap = spec.max_age
    assert isinstance(cap, int) and cap < 1000
    assert _direct_cost(1.5, 1.0, cap) <= 1e100 < _direct_cost(1.5, 1.0, cap + 1)
    assert SchedulingEnv(problem_spec=spec).max_age == SchedulingEnv(network=net).max_age == cap
    # a stable type: the cap is the 1000 that bounds the search
    assert SchedulingSpec(make_network(n_agents=4, capacity=1, agent_types=[AgentType(A=0.5)])).max_age == 1000


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ValueError, match="horizon must be"):
        SchedulingSpec(NET, horizon=0)
    with pytest.raises(TypeError, match="network must be a Network"):
        SchedulingSpec("paper")
    with pytest.raises(ValueError, match="core must be one of"):
        SchedulingSpec(NET, core="gpu")
    with pytest.raises(ValueError, match="z_max must be a positive finite float32 number"):
        ConsensusSpec(NET, z_max=1e39)
    with pytest.raises(ValueError, match="z_prior must be one of"):
        ConsensusSpec(NET, z_prior="median")
    with pytest.raises(TypeError, match="unexpected argument.*render_mode"):
        SchedulingSpec.from_kwargs(n_agents=8, capacity=2, render_mode="ansi")


def test_a_spec_and_the_keywords_are_not_both_given():
    spec = SchedulingSpec(NET, horizon=7)
    with pytest.raises(ValueError, match=r"problem_spec= already fixes .* got also horizon=9"):
        SchedulingEnv(problem_spec=spec, horizon=9)
    with pytest.raises(ValueError, match=r"got also capacity=3"):
        SchedulingVectorEnv(2, capacity=3, problem_spec=spec)
    with pytest.raises(TypeError, match="problem_spec must be a ConsensusSpec"):
        consensus_v0.parallel_env(problem_spec=spec)
    with pytest.raises(ValueError, match=r"already fixes its settings; got also horizon=9"):
        evaluate_scheduling(spec, ["greedy-age"], [0], horizon=9)
    with pytest.raises(TypeError, match="horizon is needed"):
        evaluate_scheduling(NET, ["greedy-age"], [0])


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(3, 30),
    ratio=st.floats(0.05, 0.9),
    p=st.one_of(st.floats(0.0, 0.9), st.lists(st.floats(0.0, 0.9), min_size=3, max_size=3)),
    horizon=st.integers(1, 10**6),
    max_age=st.one_of(st.none(), st.integers(1, 2000)),
    game=st.booleans(),
)
def test_json_round_trips_every_spec(n, ratio, p, horizon, max_age, game):
    capacity = min(n - 1, max(1, round(ratio * n)))
    net = make_network(n_agents=n, capacity=capacity, erasure_prob=p)
    cls = ConsensusSpec if game else SchedulingSpec
    spec = cls(net, horizon=horizon, max_age=max_age)
    text = spec.to_json()
    back = cls.from_json(text)
    assert back == spec and spec_from_dict(json.loads(text)) == spec and hash(back) == hash(spec)
    assert back.to_json() == text
    assert back.network.counts == net.counts and back.network.erasure_probs == net.erasure_probs
    assert back != spec.replace(horizon=horizon + 1)


def test_from_dict_refuses_another_problem_and_unknown_keys():
    data = SchedulingSpec(NET).to_dict()
    with pytest.raises(ValueError, match="a ConsensusSpec has problem 'consensus'"):
        ConsensusSpec.from_dict(data)
    with pytest.raises(TypeError, match="unexpected argument.*horizn"):
        SchedulingSpec.from_dict({**data, "horizn": 3})
    with pytest.raises(ValueError, match="problem must be one of"):
        spec_from_dict({**data, "problem": "routing"})
    with pytest.raises(TypeError, match="no JSON form"):
        ConsensusSpec(NET, scheduler=lambda age, rngs: -age).to_json()


def test_every_env_built_from_a_spec_is_the_env_of_its_keywords():
    kwargs = dict(n_agents=8, capacity=2, erasure_prob=(0.1, 0.3, 0.5), horizon=6, max_age=40)
    spec = SchedulingSpec.from_kwargs(**kwargs)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (6, 8)).astype(np.float32)
    a, b = SchedulingEnv(problem_spec=spec), SchedulingEnv(**kwargs)
    assert a.problem_spec == b.problem_spec == spec
    oa, ob = a.reset(seed=3)[0], b.reset(seed=3)[0]
    for act in actions:
        assert np.array_equal(oa, ob)
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
        assert ra == rb
    v, w = SchedulingVectorEnv(2, problem_spec=spec), SchedulingVectorEnv(2, **kwargs)
    assert np.array_equal(v.reset(seed=1)[0], w.reset(seed=1)[0])
    assert np.array_equal(v.step(actions[:2])[1], w.step(actions[:2])[1])
    # spaces are the env's own (each env seeds its own)
    assert a.action_space is not b.action_space and a.action_space == b.action_space

    game = ConsensusSpec.from_kwargs(network=NET, horizon=5, x0_std=2.0, z_max=50.0)
    g, h = (
        consensus_v0.parallel_env(problem_spec=game),
        consensus_v0.parallel_env(network=NET, horizon=5, x0_std=2.0, z_max=50.0),
    )
    og, oh = g.reset(seed=2)[0], h.reset(seed=2)[0]
    assert all(np.array_equal(og[k], oh[k]) for k in og)
    u = {k: np.full(1, 0.5, np.float32) for k in g.agents}
    assert g.step(u)[1] == h.step(u)[1]
    assert ConsensusVectorEnv(2, problem_spec=game).problem_spec == game
    g.max_cycles = 9
    assert g.problem_spec.horizon == 9 and g.problem_spec.replace(horizon=5) == game


def test_the_harness_takes_a_spec_and_keys_it_as_its_arguments():
    spec = SchedulingSpec(NET, horizon=30)
    with RunStore(":memory:") as store:
        bound, rows = evaluate_scheduling(NET, ["whittle"], [0, 1], 30, store=store)
        # the same runs, found in the store under the same key: nothing is computed again
        computed = []
        store_missing = store.missing

        def missing(config, seeds):
            out = store_missing(config, seeds)
            computed.extend(out)
            return out

        store.missing = missing
        bound2, rows2 = evaluate_scheduling(spec, ["whittle"], [0, 1], store=store)
        assert not computed and bound2 == bound and len(store) == 2
        assert np.array_equal(rows2[0].runs.mean_cost, rows[0].runs.mean_cost)
        evaluate_scheduling(spec.replace(max_age=60), ["whittle"], [0, 1], store=store)
        assert computed == [0, 1] and len(store) == 4
    game = ConsensusSpec(NET, horizon=20)
    one = evaluate_consensus(game, controller="zero", seeds=[0, 1])
    two = evaluate_consensus(NET, "matbp", "zero", [0, 1], 20)
    assert np.array_equal(one.run_costs, two.run_costs)
    # a prior or a cap other than the default is part of the runs' key, so it changes the result
    zero = evaluate_consensus(game.replace(z_prior="zero", max_age=50), controller="mfe", seeds=[0])
    mean = evaluate_consensus(game.replace(max_age=50), controller="mfe", seeds=[0])
    assert zero.run_costs[0] != mean.run_costs[0]


def test_a_sidecar_holds_the_spec_it_was_trained_on(tmp_path):
    game = ConsensusSpec(NET, horizon=11, max_age=60, scheduler="whittle", u_max=9.0)
    from matbp_envs.envs.consensus_wrappers import ConsensusNormalization

    norm = ConsensusNormalization.for_env(consensus_v0.parallel_env(problem_spec=game))
    write_artifact(tmp_path / "m.zip", "consensus", game.network, sidecar_env(game), norm)
    assert spec_from_sidecar(read_artifact(tmp_path / "m.zip")) == game
    spec = SchedulingSpec(NET, horizon=13)
    write_artifact(tmp_path / "s.zip", "scheduling", spec.network, sidecar_env(spec), None)
    assert spec_from_sidecar(read_artifact(tmp_path / "s.zip")) == spec


@dataclasses.dataclass(frozen=True, eq=False)
class AgeOnlySpec(SchedulingSpec):
    """A variant of the problem whose agents' types are hidden: the observation is the AoI alone."""

    def spaces(self):
        action, _ = super().spaces()
        high = np.full((self.network.n_agents, 1), self.max_age, np.float32)
        return action, gymnasium.spaces.Box(np.zeros_like(high), high, dtype=np.float32)

    def observation(self):
        return lambda age: np.asarray(age, np.float32)[..., None]


def test_a_variant_of_the_problem_is_a_subclass_of_its_spec():
    spec = AgeOnlySpec(NET, horizon=5)
    env = SchedulingEnv(problem_spec=spec)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8, 1) and env.observation_space.contains(obs)
    vec = SchedulingVectorEnv(3, problem_spec=spec)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (3, 8, 1) and vec.observation_space.contains(obs)
    # the dynamics are the problem's: the costs are those of the env that shows the types
    plain = SchedulingEnv(problem_spec=SchedulingSpec(NET, horizon=5))
    plain.reset(seed=0)
    action = np.linspace(-1, 1, 8, dtype=np.float32)
    for _ in range(5):
        assert env.step(action)[1] == plain.step(action)[1]
    gymnasium.register("test/AgeOnlyScheduling-v0", entry_point=SchedulingEnv, kwargs={"problem_spec": spec})
    try:
        made = gymnasium.make("test/AgeOnlyScheduling-v0")
        assert made.observation_space.shape == (8, 1) and made.unwrapped.problem_spec == spec
    finally:
        del gymnasium.registry["test/AgeOnlyScheduling-v0"]


def test_a_normalisation_is_made_from_the_spec_as_from_its_env():
    from matbp_envs.envs.consensus_wrappers import ConsensusNormalization
    from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization

    spec = SchedulingSpec(NET, max_age=77)
    assert SchedulingNormalization.for_env(spec) == SchedulingNormalization.for_env(SchedulingEnv(problem_spec=spec))
    assert SchedulingNormalization.for_env(spec, knee=None).max_age == 77
    game = ConsensusSpec(NET, max_age=50)
    got = ConsensusNormalization.for_env(game, z_scale=3.0)
    assert got == ConsensusNormalization.for_env(consensus_v0.parallel_env(problem_spec=game), z_scale=3.0)
    assert (got.state_dim, got.control_dim, got.n_types, got.max_age) == (1, 1, 3, 50)
