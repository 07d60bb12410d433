"""An agent-wise (permutation-equivariant) actor-critic for ``matbp/Scheduling-v0`` in SB3.

The observation is one row per agent, ``[normalised AoI, type one-hot]``, shape (N, 1 + n_types).
:class:`AgentwisePolicy` applies one shared network to every row and joins it with a population
summary pooled over the agents, so its weights do not depend on N (nor on C or p):

| part        | computes                                                                    |
|-------------|-----------------------------------------------------------------------------|
| embedding   | e_i = MLP(row_i), the same MLP for every agent                              |
| summary     | m = mean_i e_i (invariant under a permutation of the agents)                |
| score       | h_i = MLP([e_i, m]); mean score mu_i = (1 + tanh h_i) / 2 in (0, 1)         |
| value       | V = MLP(mean_i e'_i), with its own per-agent embedding e'_i = MLP'(row_i)   |
| agent value | V_i = MLP([e'_i, mean_j e'_j]) (``critic="agent"``: one value per agent)     |
| noise       | a_i = mu_i + sigma eps_i, one learned log sigma for all agents              |

The critic has its own embedding: the value loss, whose scale is that of the returns, then never
moves the scores (with a shared embedding it wrecked a good start within a few updates).
Permuting the agents permutes the scores and leaves the value unchanged. The deterministic
scores lie in (0, 1): every agent requests and the env sends the C highest, so the policy acts
as a ranking, which is all a work-conserving scheduler needs (idle capacity never lowers the
AoI cost).

The log-probability and the entropy of the N independent scores are *averaged* over the agents
(``per_agent=True``, the default): PPO's ratio is then the geometric mean of the per-agent
ratios, so its clip range and the entropy coefficient mean the same thing at any N.
With ``critic="agent"`` the critic gives one value per agent, for
:class:`~matbp_envs.integrations.agentwise_ppo.AgentwisePPO`, which credits each agent with its
own priced cost instead of the population's one return.

:func:`whittle_logits` and :func:`imitate` fit the score logits h to a reference index (the
Whittle index by default) on states the reference visits: a start for PPO that is already a good
scheduler. :meth:`AgentwisePolicy.scores` evaluates the mean scores for observations of any N
(SB3's ``predict`` checks the observation shape against the training one; the loaders of
:mod:`matbp_envs.integrations.sb3_scheduler` call this instead).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from matbp_envs.model import Network, check_int, check_real
from matbp_envs.model.numerics import log

__all__ = [
    "AgentwisePolicy",
    "CRITICS",
    "PerAgentGaussian",
    "IMITATED",
    "whittle_logits",
    "imitate",
    "critic_warmup_callback",
    "is_agentwise",
]


CRITICS = ("pooled", "agent")


def _mlp(sizes: list[int], activation: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class PerAgentGaussian(DiagGaussianDistribution):
    """Independent Gaussian scores whose log-probability and entropy are means over the agents
    (``per_agent=True``) or sums (``False``, SB3's convention)."""

    def __init__(self, action_dim: int, per_agent: bool = True):
        super().__init__(action_dim)
        self.per_agent = per_agent

    def agent_log_prob(self, actions: th.Tensor) -> th.Tensor:
        """Log-probability of each agent's score (..., N), not reduced."""
        return self.distribution.log_prob(actions)

    def agent_entropy(self) -> th.Tensor:
        """Entropy of each agent's score (..., N), not reduced."""
        return self.distribution.entropy()

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        lp = self.distribution.log_prob(actions)
        return lp.mean(dim=-1) if self.per_agent else lp.sum(dim=-1)

    def entropy(self) -> th.Tensor:
        ent = self.distribution.entropy()
        return ent.mean(dim=-1) if self.per_agent else ent.sum(dim=-1)


class AgentwisePolicy(ActorCriticPolicy):
    """SB3 actor-critic whose weights act on any number of agents (see the module docstring).

    ``PPO(AgentwisePolicy, env, policy_kwargs={...})`` with the keyword arguments:

    Args:
        embed_arch: hidden sizes of the per-agent embedding (its output has the last size).
        score_arch: hidden sizes of the score head over [e_i, m].
        value_arch: hidden sizes of the value head over m.
        log_std_init: initial log sigma of the scores (the scores' mean lies in (0, 1)).
        per_agent: average (True) or sum (False) the log-probability over the agents.
        critic: ``"pooled"``, one value of the population (SB3's PPO), or ``"agent"``, one value
            per agent from its own row and the pooled summary (for ``AgentwisePPO``).
        activation_fn: activation of every hidden layer.

    The observation space must be a Box of shape (N, F) and the action space a Box of shape (N,).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule,
        embed_arch: list[int] | None = None,
        score_arch: list[int] | None = None,
        value_arch: list[int] | None = None,
        log_std_init: float = -3.0,
        per_agent: bool = True,
        critic: str = "pooled",
        activation_fn: type[nn.Module] = nn.Tanh,
        **kwargs: Any,
    ):
        if critic not in CRITICS:
            raise ValueError(f"critic must be one of {CRITICS}, got {critic!r}")
        if not (isinstance(observation_space, spaces.Box) and len(observation_space.shape) == 2):
            raise ValueError(f"observation_space must be a Box of shape (N, F), got {observation_space}")
        if not (isinstance(action_space, spaces.Box) and action_space.shape == observation_space.shape[:1]):
            raise ValueError(f"action_space must be a Box of shape ({observation_space.shape[0]},), got {action_space}")
        for key in ("net_arch", "use_sde", "share_features_extractor"):
            if kwargs.get(key):
                raise ValueError(f"AgentwisePolicy builds its own networks; {key} is not supported")
        kwargs.pop("net_arch", None)
        self.embed_arch = list(embed_arch or [64, 64])
        self.score_arch = list(score_arch or [64])
        self.value_arch = list(value_arch or [64])
        self.per_agent = bool(per_agent)
        self.critic = critic
        self.n_features = int(observation_space.shape[1])
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[],
            activation_fn=activation_fn,
            log_std_init=log_std_init,
            ortho_init=False,
            **kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.pop("net_arch", None)
        data.update(
            embed_arch=self.embed_arch,
            score_arch=self.score_arch,
            value_arch=self.value_arch,
            per_agent=self.per_agent,
            critic=self.critic,
        )
        return data

    def _build(self, lr_schedule) -> None:
        self.action_dist = PerAgentGaussian(int(self.action_space.shape[0]), self.per_agent)
        act, emb = self.activation_fn, self.embed_arch[-1]
        self.embed = _mlp([self.n_features, *self.embed_arch], act)
        self.embed.append(act())
        self.score_net = _mlp([2 * emb, *self.score_arch, 1], act)
        self.value_embed = _mlp([self.n_features, *self.embed_arch], act)
        self.value_embed.append(act())
        self.value_head = _mlp([emb if self.critic == "pooled" else 2 * emb, *self.value_arch, 1], act)
        self.log_std = nn.Parameter(th.full((1,), float(self.log_std_init)))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    # -- the networks, for any N -----------------------------------------------------------------

    def _rows(self, obs: th.Tensor) -> th.Tensor:
        obs = obs.float()
        if obs.dim() == 2:
            obs = obs.unsqueeze(0)
        if obs.dim() != 3 or obs.shape[-1] != self.n_features:
            raise ValueError(f"observations must have shape (batch, N, {self.n_features}), got {tuple(obs.shape)}")
        return obs

    def latent(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Per-agent embeddings (B, N, E) and the pooled summary (B, E)."""
        e = self.embed(self._rows(obs))
        return e, e.mean(dim=1)

    def logits(self, obs: th.Tensor) -> th.Tensor:
        """Score logits h (B, N): the mean score is (1 + tanh h) / 2."""
        e, m = self.latent(obs)
        joined = th.cat([e, m.unsqueeze(1).expand_as(e)], dim=-1)
        return self.score_net(joined).squeeze(-1)

    def scores(self, obs) -> np.ndarray:
        """Deterministic scores (mean actions) for observations (B, N, F) or (N, F) of any N."""
        with th.no_grad():
            h = self.logits(th.as_tensor(np.asarray(obs), device=self.device))
            return (0.5 + 0.5 * th.tanh(h)).cpu().numpy()

    def _distribution(self, obs: th.Tensor) -> PerAgentGaussian:
        mean = 0.5 + 0.5 * th.tanh(self.logits(obs))
        self.action_dist.action_dim = mean.shape[-1]
        return self.action_dist.proba_distribution(mean, self.log_std)

    # -- SB3's interface ---------------------------------------------------------------------------

    def forward(self, obs: th.Tensor, deterministic: bool = False):
        dist = self._distribution(obs)
        actions = dist.get_actions(deterministic=deterministic)
        return actions, self.predict_values(obs), dist.log_prob(actions)

    def evaluate_actions(self, obs: th.Tensor, actions: th.Tensor):
        dist = self._distribution(obs)
        return self.predict_values(obs), dist.log_prob(actions), dist.entropy()

    def get_distribution(self, obs: th.Tensor) -> PerAgentGaussian:
        return self._distribution(obs)

    def predict_values(self, obs: th.Tensor) -> th.Tensor:
        if self.critic == "agent":  # the mean of the agents' values, shape (B, 1)
            return self.agent_values(obs).mean(dim=1, keepdim=True)
        return self.value_head(self.value_embed(self._rows(obs)).mean(dim=1))

    def agent_values(self, obs: th.Tensor) -> th.Tensor:
        """One value per agent (B, N), from its row and the pooled summary (``critic="agent"``)."""
        if self.critic != "agent":
            raise ValueError(f"agent_values needs critic='agent', this policy has critic={self.critic!r}")
        e = self.value_embed(self._rows(obs))
        joined = th.cat([e, e.mean(dim=1, keepdim=True).expand_as(e)], dim=-1)
        return self.value_head(joined).squeeze(-1)

    def actor_parameters(self) -> list[nn.Parameter]:
        """The parameters that move the scores (embedding, score head, log sigma)."""
        return [*self.embed.parameters(), *self.score_net.parameters(), self.log_std]

    def set_actor_trainable(self, trainable: bool) -> None:
        """Freeze (False) or free the actor; a frozen actor lets PPO fit the critic alone."""
        for p in self.actor_parameters():
            p.requires_grad_(trainable)
        if not trainable:
            for p in self.actor_parameters():
                p.grad = None


def critic_warmup_callback(steps: int):
    """An SB3 callback that keeps the actor of an :class:`AgentwisePolicy` frozen for the first
    ``steps`` env steps (whole rollouts), so that PPO fits the critic before it moves the scores."""
    from stable_baselines3.common.callbacks import BaseCallback

    steps = check_int("steps", steps, 0)

    class CriticWarmup(BaseCallback):
        def __init__(self):
            super().__init__()
            self.frozen: bool | None = None

        def _on_rollout_end(self) -> None:
            # the update that follows this rollout sees num_timesteps steps
            frozen = self.num_timesteps <= steps
            if frozen != self.frozen:
                self.model.policy.set_actor_trainable(not frozen)
                self.frozen = frozen

        def _on_step(self) -> bool:
            return True

    return CriticWarmup()


def is_agentwise(model) -> bool:
    """Whether an SB3 model's policy is an :class:`AgentwisePolicy`."""
    return isinstance(getattr(model, "policy", None), AgentwisePolicy)


# -- imitation of a reference index ----------------------------------------------------------------


IMITATED = ("whittle", "greedy-cost")


def whittle_logits(network: Network, max_age: int, scale: float = 3.0, reference: str = "whittle") -> np.ndarray:
    """Score logits (n_types, max_age + 1) that rank agents as a reference index does.

    ``reference="whittle"``: h = log(W / lambda) / scale, with lambda the relaxed problem's
    multiplier (the index at the relaxed thresholds), so the agents at the boundary of the C sent
    sit near h = 0, where tanh keeps them apart. ``"greedy-cost"``: h = log(c(tau) / c_0) / scale
    with c_0 the median slot cost over the types at tau < 10 (the myopic index, a weaker start).
    Clipped to [-4, 4].
    """
    from matbp_envs.policies.schedulers import Whittle
    from matbp_envs.theory.aoi import cost
    from matbp_envs.theory.relaxed import relaxed_solution

    scale = check_real("scale", scale, 0.0, open_lo=True)
    if reference not in IMITATED:
        raise ValueError(f"reference must be one of {IMITATED}, got {reference!r}")
    if reference == "whittle":
        index = Whittle(network, max_age).index
        lam = max(float(relaxed_solution(network).multiplier), 1e-12)
        logit = log(np.maximum(index, 1e-12) / lam)
    else:
        costs = np.stack([cost(t, np.arange(max_age + 1)) for t in network.types])
        log_cost = log(np.maximum(costs, 1e-300))  # c(0) = 0: clipped below with the rest
        logit = log_cost - np.median(log_cost[:, :10])
    return np.clip(logit / scale, -4.0, 4.0).astype(np.float32)


def _noisy_whittle(network: Network, max_age: int, noise: float, rng: np.random.Generator):
    """The Whittle scheduler with Gaussian noise of std ``noise`` (from ``rng``) on its scores,
    clipped to [-1, 1]: its runs visit the states near the Whittle path too."""
    from matbp_envs.policies.schedulers import Whittle

    class NoisyWhittle(Whittle):
        name = "noisy-whittle"

        def scores(self, age, rngs):
            s = super().scores(age, rngs) + rng.normal(0.0, noise, age.shape).astype(np.float32)
            return np.clip(s, -1, 1).astype(np.float32)

    return NoisyWhittle(network, max_age)


def imitate(
    policy: AgentwisePolicy,
    network: Network,
    normalization,
    max_age: int,
    *,
    runs: int = 16,
    slots: int = 600,
    epochs: int = 300,
    batch_size: int = 64,
    learning_rate: float = 3e-3,
    noise: float = 0.05,
    seed: int = 0,
    reference: str = "whittle",
) -> dict[str, float]:
    """Fit the policy's score logits to :func:`whittle_logits` of ``reference`` on states of
    Whittle rollouts.

    The states come from ``runs`` runs of ``slots`` slots of the Whittle scheduler with Gaussian
    noise of std ``noise`` on its scores (so that the states near its path are seen too); every
    row's fitted logit depends only on its own AoI and type. Returns the final loss and the
    fraction of pairs of agents (in a state) that the fitted scores order as the Whittle logits do.
    """
    from matbp_envs.core.observations import SchedulingObservation
    from matbp_envs.core.scheduling import SchedulingModel

    runs, slots = check_int("runs", runs, 1), check_int("slots", slots, 1)
    epochs, batch_size = check_int("epochs", epochs, 1), check_int("batch_size", batch_size, 1)
    logits = whittle_logits(network, max_age, reference=reference)
    ages = []

    def keep(k, age):
        if k >= slots // 10:
            ages.append(age.copy())

    noisy = _noisy_whittle(network, max_age, noise, np.random.default_rng(seed))
    model = SchedulingModel(network, max_age=max_age)
    model.rollout(noisy, slots, [seed * 1000 + r for r in range(runs)], on_slot=keep)
    ages = np.concatenate(ages)  # (states, N)
    obs = SchedulingObservation(network)(ages)
    obs = obs if normalization is None else normalization.observation(obs)
    y = logits.reshape(-1)[network.type_index * (max_age + 1) + ages]
    x_t, y_t = th.as_tensor(obs, device=policy.device), th.as_tensor(y, device=policy.device)
    opt = th.optim.Adam([*policy.embed.parameters(), *policy.score_net.parameters()], lr=learning_rate)
    gen = th.Generator().manual_seed(seed)
    loss = th.tensor(0.0)
    for _ in range(epochs):
        idx = th.randint(0, len(x_t), (batch_size,), generator=gen)
        loss = nn.functional.smooth_l1_loss(policy.logits(x_t[idx]), y_t[idx], beta=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with th.no_grad():
        pick = th.randint(0, len(x_t), (min(256, len(x_t)),), generator=gen)
        h, t = policy.logits(x_t[pick]), y_t[pick]
        dh, dt = h[:, :, None] - h[:, None, :], t[:, :, None] - t[:, None, :]
        strict = dt.abs() > 1e-6
        agree = ((dh * dt > 0) & strict).sum() / strict.sum().clamp(min=1)
    return {"loss": float(loss.detach()), "pair_agreement": float(agree), "states": int(len(x_t))}
