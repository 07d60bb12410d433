"""Exploitability: edge cases of the inputs, the age chain and the reported fields."""

from __future__ import annotations

import numpy as np
import pytest

from matbp_envs.model import AgentType, Network, make_network, paper_types
from matbp_envs.theory.mfe import mean_field_equilibrium
from matbp_envs.theory.nash import (
    DeliveryMoments,
    centralised_exploitability,
    delivery_moments_from_ages,
    exploitability,
    full_information_moments,
    policy_cost,
    relaxed_delivery_moments,
)

pytestmark = pytest.mark.usefixtures("quiet_assumption")


def _path_moments(t, p, kappa, eta, horizon):
    """D_k, E_k by walking every delivery pattern of slots 0..horizon with its probability.

    From the definitions: after a delivery the error restarts from 0 and grows to P(a) after a
    undelivered slots, P(a) = sum_{l<a} A^l C_W A^l^T; before any delivery the decoder holds the
    propagated prior, error covariance C0_k = A^k x0_cov A^k^T + P(k). A delivery at slot k has
    innovation covariance P(tau_k + 1) (C0_k if none before); no delivery leaves error P(tau_k + 1).
    Patterns of probability 0 are not followed (a threshold far above 0 leaves one path up to it).
    """
    A, C, S0 = t.A, t.C_W, t.x0_cov
    n = A.shape[0]
    powers = [np.linalg.matrix_power(A, l) for l in range(horizon + 1)]
    P = [sum((powers[l] @ C @ powers[l].T for l in range(a)), np.zeros((n, n))) for a in range(horizon + 2)]
    C0 = [powers[k] @ S0 @ powers[k].T + P[k] for k in range(horizon + 1)]
    D = np.zeros((horizon + 1, n, n))
    E = np.zeros((horizon + 1, n, n))

    def walk(k, prob, tau, before):
        if k > horizon:
            return
        attempt = 1.0 if tau > kappa else (eta if tau == kappa else 0.0)
        s = attempt * (1.0 - p)
        cov = P[tau + 1] if before else C0[k]
        if s > 0:
            D[k] += prob * s * cov
            walk(k + 1, prob * s, 0, True)
        if s < 1:
            E[k] += prob * (1 - s) * cov
            walk(k + 1, prob * (1 - s), tau + 1, before)

    walk(0, 1.0, 0, False)
    return D, E


@pytest.mark.parametrize("p", [1e-40, 1e-20, 0.3])
def test_relaxed_moments_match_path_enumeration_down_to_a_near_perfect_channel(p):
    # p = 1e-20, 1e-40: the age cap above kappa is a few slots only, and must still hold
    # kappa + 1 (attempt for sure) apart from kappa (attempt w.p. eta)
    t = AgentType(
        A=[[1.2, 0.3], [0.0, 0.7]],
        B=[[0.0], [1.0]],
        C_W=[[1.0, 0.2], [0.2, 0.5]],
        Q=np.eye(2),
        R=1.0,
        x0_cov=[[2.0, 0.0], [0.0, 1.0]],
        name="v",
    )
    kappa, eta, T = 2, 0.5, 9
    mom = relaxed_delivery_moments(t, p, kappa, eta, T)
    D, E = _path_moments(t, p, kappa, eta, T)
    np.testing.assert_allclose(mom.D, D, rtol=1e-12, atol=1e-12 * np.abs(D).max())
    np.testing.assert_allclose(mom.E, E, rtol=1e-12, atol=1e-12 * np.abs(E).max())


@pytest.mark.filterwarnings("error::RuntimeWarning")  # nothing that cannot be reached is computed
@pytest.mark.parametrize("p, kappa", [(0.0, 152), (5e-33, 151)])
def test_relaxed_moments_stay_finite_where_the_error_covariance_nearly_overflows(p, kappa):
    # A = 10: P(a) ~ 100^(a-1) is finite up to a = 155, inf from 156. Ages above kappa + 1 have
    # probability 0 (p = 0) or ~p^j, and the cap must not bring a P(156) into the sums (0 * inf)
    t = AgentType(A=10.0, B=1.0, C_W=1.0, Q=1.0, R=1.0, name="fast")
    T = 153  # C0_T ~ 100^153 is still finite
    mom = relaxed_delivery_moments(t, p, kappa, 0.5, T)
    D, E = _path_moments(t, p, kappa, 0.5, T)
    assert np.all(np.isfinite(mom.D)) and np.all(np.isfinite(mom.E))
    np.testing.assert_allclose(mom.D, D, rtol=1e-12, atol=0)
    np.testing.assert_allclose(mom.E, E, rtol=1e-12, atol=0)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # nothing that cannot be reached is computed
def test_delivery_moments_from_ages_near_overflow_by_hand():
    # A = 10, C_W = x0_cov = 1: P(a) = (100^a - 1) / 99 (finite up to a = 155), C0_k = 100^k + P(k).
    # Two runs over 154 slots: one never delivered (ages 1..154), one delivered at slot 10 only.
    t = AgentType(A=10.0, B=1.0, C_W=1.0, Q=1.0, R=1.0, name="fast")
    k = np.arange(154)
    second = np.where(k < 10, k + 1, k - 10)
    mom = delivery_moments_from_ages(t, np.stack([k + 1, second]))
    P = lambda a: (100.0**a - 1) / 99  # noqa: E731
    C0 = 100.0**k + P(k)
    D = np.zeros(154)
    D[10] = 0.5 * C0[10]  # a first delivery: the innovation is the prior's error
    E = 0.5 * (C0 + np.where(k < 10, C0, np.where(k == 10, 0.0, P(k - 10.0))))
    np.testing.assert_allclose(mom.D[:, 0, 0], D, rtol=1e-12, atol=0)
    np.testing.assert_allclose(mom.E[:, 0, 0], E, rtol=1e-12, atol=0)


def test_delivery_moments_from_ages_message_is_exact():
    with pytest.raises(ValueError, match=r"^ages must be a non-negative integer array \(\.\.\., T\+1\)$"):
        delivery_moments_from_ages(paper_types()[0], np.array([1, -1]))


def test_policy_cost_of_an_empty_window_is_the_terminal_value_in_floating_point():
    # T = 0 slots: only E[Z_0^T P_T Z_0 + 2 p_T^T Z_0] = tr(P_T S_0) + m0^T P_T m0 + 2 p_T^T m0; an
    # integer mean whose square is beyond int64 is still a real number
    m0 = [4_000_000_000, -3]
    S0 = np.array([[0.5, 0.1], [0.1, 2.0]])
    PT, pT = np.array([[1.0, 0.25], [0.25, 2.0]]), np.array([0.5, -1.0])
    mom = DeliveryMoments(D=S0[None], E=np.zeros((1, 2, 2)))
    A, B = np.eye(2), np.array([[1.0], [0.0]])
    run, term = policy_cost(
        A, B, np.eye(2), np.eye(1), np.zeros((1, 2)), np.zeros((0, 1)), np.zeros((1, 2)), m0, mom, (PT, pT)
    )
    assert run.shape == (0,)
    x, y = 4e9, -3.0
    expected = (0.5 * 1.0 + 2 * 0.1 * 0.25 + 2.0 * 2.0) + (x * x + 2 * 0.25 * x * y + 2.0 * y * y) + 2 * (0.5 * x - y)
    assert term == pytest.approx(expected, rel=1e-12)


def test_a_type_without_state_cost_gains_nothing_and_has_no_slope():
    # Q = 0: the MFE policy and the BR are both u = 0, so eps = 0 exactly; a log-log slope needs
    # positive eps, so that type's slope is NaN while the other type's is the least-squares one
    z = AgentType(A=0.9, B=0.5, C_W=1.0, Q=0.0, R=1.0, share=0.5, name="z")
    o = paper_types()[2].replace(share=0.5)
    ns = (4, 10, 40)
    x = np.log(ns)
    for res in (exploitability([z, o], ns, 30), centralised_exploitability([z, o], ns)):
        assert np.all(res.epsilon[:, 0] == 0.0)
        assert np.isnan(res.slopes[0])
        y = np.log(res.epsilon[:, 1])
        ls = ((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum()
        assert res.slopes[1] == pytest.approx(ls, rel=1e-10)
        assert res.slope_max == pytest.approx(ls, rel=1e-10)


def test_exploitability_reports_its_fields_and_the_slope_of_the_worst_type():
    types = paper_types()
    ns, T = (6, 12, 30), 20
    res = exploitability(types, ns, T, information="decoder", terminal="none")
    assert res.n_agents == ns and res.type_labels == tuple(t.label for t in types)
    assert (res.information, res.terminal, res.horizon) == ("decoder", "none", T)
    x, y = np.log(ns), np.log(res.epsilon.max(axis=1))
    assert res.slope_max == pytest.approx(((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum())
    # without a terminal value eps is by definition J(MFE) - J(BR), both with the others' fluctuation
    np.testing.assert_allclose(res.epsilon, res.cost_mfe - res.cost_br, rtol=1e-10)
    c = centralised_exploitability(types, ns)
    assert c.n_agents == ns and c.type_labels == tuple(t.label for t in types)


def test_decoder_moments_replace_the_relaxed_chain():
    # Z = X handed in as the decoder's moments is full information
    types = paper_types()
    T = 20
    eq = mean_field_equilibrium(types, T)
    full = exploitability(types, (9,), T, equilibrium=eq)
    given = exploitability(
        types,
        (9,),
        T,
        "decoder",
        equilibrium=eq,
        moments=lambda net: [full_information_moments(t, T) for t in net.types],
    )
    np.testing.assert_allclose(given.epsilon, full.epsilon, rtol=1e-12)
    np.testing.assert_allclose(given.cost_mfe, full.cost_mfe, rtol=1e-12)
    chain = exploitability(types, (9,), T, "decoder", equilibrium=eq)
    assert np.all(np.abs(chain.epsilon - full.epsilon) > 1e-6 * full.epsilon)


def test_network_arguments_override_and_default_as_documented():
    types = paper_types()
    T = 20
    eq = mean_field_equilibrium(types, T)
    # an explicit C/N and p override those of a Network
    net = Network(types=types, counts=(3, 3, 3), capacity=2, erasure_prob=0.2)
    a = exploitability(net, (9,), T, "decoder", equilibrium=eq, capacity_ratio=0.45, erasure_prob=0.3)
    b = exploitability(Network(types, (3, 3, 3), 4, 0.3), (9,), T, "decoder", equilibrium=eq)  # C = round(0.45 * 9)
    np.testing.assert_array_equal(a.epsilon, b.epsilon)
    # a sequence of types without them: C/N = 0.25 (C = round(2.25) = 2) and p = 0.2
    c = exploitability(types, (9,), T, "decoder", equilibrium=eq)
    d = exploitability(Network(types, (3, 3, 3), 2, 0.2), (9,), T, "decoder", equilibrium=eq)
    np.testing.assert_array_equal(c.epsilon, d.epsilon)
    assert np.all(np.abs(a.epsilon - c.epsilon) > 1e-6 * c.epsilon)  # the two settings differ


def test_a_preset_name_is_its_network_of_900_agents():
    # the shares of a preset are those of its 900-agent network, and C/N and p pass through
    kw = dict(capacity_ratio=0.45, erasure_prob=0.3)
    a = exploitability("paper", (9, 30), 20, "decoder", **kw)
    b = exploitability(make_network(900, **kw), (9, 30), 20, "decoder")
    np.testing.assert_array_equal(a.epsilon, b.epsilon)
    c = exploitability(make_network(900), (9, 30), 20, "decoder")
    assert np.all(np.abs(a.epsilon - c.epsilon) > 1e-6 * c.epsilon)
    # shares of a 901-agent network are not the preset's
    uneven = make_network(901, **kw)
    d = exploitability(uneven, (9, 30), 20, "decoder")
    assert not np.array_equal(a.epsilon, d.epsilon)


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(capacity_ratio=1.5), r"^capacity_ratio must be in \(0, 1\), got 1.5"),
        (dict(erasure_prob=1.5), r"^erasure_prob must be in \[0, 1\), got 1.5"),
    ],
)
def test_centralised_exploitability_checks_the_network_arguments(kw, message):
    with pytest.raises(ValueError, match=message):
        centralised_exploitability("paper", (9,), **kw)


def test_deviation_problem_without_a_stabilising_solution_names_the_type():
    # the others' equilibrium is given (solved for another type); agent i's own LQ problem then
    # has no stabilising solution: the error names agent i's type
    good = AgentType(A=0.9, B=0.5, C_W=1.0, Q=1.0, R=1.0, name="fine")
    stuck = AgentType(A=2.0, B=0.0, C_W=1.0, Q=1.0, R=1.0, name="stuck")
    eq = mean_field_equilibrium([good], 10)
    with pytest.raises(ValueError, match=r"^type stuck: \(A, B\) is not stabilisable"):
        exploitability([stuck], (2,), 10, equilibrium=eq)


def test_an_n_without_gain_is_left_out_of_the_slope():
    # all means 0 and, at N = 4, a decoder that never receives (D = 0): Z stays at its prior 0, both
    # policies apply u = 0 and eps = 0 exactly; log eps = -inf there, so the slope uses N = 8, 16
    t = AgentType(A=0.9, B=0.5, C_W=1.0, Q=1.0, R=1.0, name="t")
    T = 20
    silent = DeliveryMoments(D=np.zeros((T + 1, 1, 1)), E=np.zeros((T + 1, 1, 1)))
    res = exploitability(
        [t],
        (4, 8, 16),
        T,
        "decoder",
        moments=lambda net: [silent if net.n_agents == 4 else full_information_moments(t, T)],
    )
    assert res.epsilon[0, 0] == 0.0 and np.all(res.epsilon[1:, 0] > 0)
    two_point = np.log(res.epsilon[2, 0] / res.epsilon[1, 0]) / np.log(2)
    assert res.slopes[0] == pytest.approx(two_point, rel=1e-12)
    assert res.slope_max == pytest.approx(two_point, rel=1e-12)
