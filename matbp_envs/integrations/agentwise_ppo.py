"""PPO with per-agent credit for an agent-wise scheduling policy.

SB3's PPO gives the N scores of a slot one advantage, that of the population's mean cost: the
effect of one agent's score noise on the return is buried under the noise of the N - 1 others,
so the signal per sample falls like 1 / sqrt(N). :class:`AgentwisePPO` credits each agent with
its *own priced* cost instead,

    r_i = -g(c(tau_i) / LB) - lambda * sent_i / LB,

with lambda the multiplier of the relaxed problem (the price of one attempt) and g the reward's
soft knee. Exactly C agents are sent in a slot (every deterministic score lies in (0, 1), so
every agent requests), so below the knee the sum of the r_i is the population's reward up to the
constant lambda C / LB: the price stands for the cost that agent i's attempt puts on the agent it
displaced. Each agent then has its own advantage (GAE on a per-agent value, ``critic="agent"`` of
:class:`~matbp_envs.integrations.agentwise.AgentwisePolicy`) and its own clipped ratio; the
weights stay shared, so every agent-slot is a sample of one rule.

The env must be the SB3 adapter over ``SchedulingVectorEnv`` (``train/scheduling_ppo.py``
builds it); the raw AoI and the capacity are read from it. A saved model loads with
``PPO.load`` (the policy carries everything an evaluation needs).
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F

from matbp_envs.envs.normalization import soft_knee
from matbp_envs.integrations.agentwise import AgentwisePolicy
from matbp_envs.model import check_real

__all__ = ["AgentwisePPO", "sent_mask", "agent_gae"]


def sent_mask(scores: np.ndarray, capacity: int) -> np.ndarray:
    """The agents the BS sends for ``scores`` (R, N): those with a score > 0, at most the
    ``capacity`` highest. Ties at the boundary are broken by index, not at random as in the env:
    Gaussian scores tie with probability 0 (and clipping at 1 makes a tie only among agents that
    are all sent unless more than C sit at 1)."""
    request = scores > 0
    if capacity >= scores.shape[1]:
        return request
    key = np.where(request, scores, -np.inf)
    top = np.argpartition(-key, capacity - 1, axis=1)[:, :capacity]
    sent = np.zeros_like(request)
    np.put_along_axis(sent, top, True, axis=1)
    return sent & request


def agent_gae(rewards, values, starts, last_values, last_dones, gamma: float, lam: float):
    """GAE per agent: ``rewards``, ``values`` (T, E, N); ``starts`` (T, E), True where a step
    begins an episode (SB3's ``episode_starts``); ``last_values`` (E, N) and ``last_dones`` (E,)
    after the last step. Returns (advantages, returns), both (T, E, N)."""
    adv = np.zeros_like(rewards)
    last = np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        if t == len(rewards) - 1:
            cont, nxt = 1.0 - last_dones.astype(np.float32), last_values
        else:
            cont, nxt = 1.0 - starts[t + 1].astype(np.float32), values[t + 1]
        delta = rewards[t] + gamma * nxt * cont[:, None] - values[t]
        last = delta + gamma * lam * cont[:, None] * last
        adv[t] = last
    return adv, adv + values


class AgentwisePPO(PPO):
    """PPO whose advantages, ratios and values are per agent (see the module docstring).

    Args:
        policy: :class:`AgentwisePolicy` (built with ``critic="agent"``: it is set here).
        env: the SB3 adapter over a ``SchedulingVectorEnv`` (normalised or not).
        price: lambda, the cost of one attempt; default the relaxed problem's multiplier.
        **kwargs: PPO's (``batch_size`` counts slots, each with its N agent-samples).
    """

    def __init__(self, policy, env, price: float | None = None, **kwargs):
        if policy not in (AgentwisePolicy, "AgentwisePolicy") and not (
            isinstance(policy, type) and issubclass(policy, AgentwisePolicy)
        ):
            raise ValueError(f"AgentwisePPO needs AgentwisePolicy, got {policy!r}")
        kwargs["policy_kwargs"] = {**(kwargs.get("policy_kwargs") or {}), "critic": "agent"}
        super().__init__(policy, env, **kwargs)
        from matbp_envs.theory.relaxed import relaxed_solution

        network = env.get_attr("network")[0]
        relaxed = relaxed_solution(network)
        self.price = float(relaxed.multiplier if price is None else check_real("price", price, 0.0))
        self.capacity = int(network.capacity)
        self.cost_scale = float(relaxed.lower_bound)
        norm = env.get_attr("normalization")[0] if self._has(env, "normalization") else None
        self.knee = None if norm is None else norm.knee
        self.cost_table = np.asarray(env.get_attr("model")[0].cost_table)
        self.type_index = np.asarray(network.type_index)
        self.agent_rollout: dict[str, np.ndarray] = {}

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "agent_rollout"]

    @staticmethod
    def _has(env, name: str) -> bool:
        try:
            env.get_attr(name)
        except AttributeError:
            return False
        return True

    def agent_rewards(self, age: np.ndarray, sent: np.ndarray) -> np.ndarray:
        """r_i of the module docstring for raw ages (E, N) and the sent mask (E, N)."""
        c = self.cost_table[self.type_index, age] / self.cost_scale
        return (-soft_knee(c, self.knee) - self.price * sent / self.cost_scale).astype(np.float32)

    # -- rollouts ----------------------------------------------------------------------------------

    def collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps: int) -> bool:
        self.policy.set_training_mode(False)
        callback.on_rollout_start()
        T, E = n_rollout_steps, env.num_envs
        obs0 = np.asarray(self._last_obs)
        N = obs0.shape[1]
        buf = {
            "obs": np.zeros((T, *obs0.shape), np.float32),
            "actions": np.zeros((T, E, N), np.float32),
            "log_prob": np.zeros((T, E, N), np.float32),
            "values": np.zeros((T, E, N), np.float32),
            "rewards": np.zeros((T, E, N), np.float32),
            "starts": np.zeros((T, E), bool),
        }
        dones = np.zeros(E, bool)
        for t in range(T):
            age = np.array(env.get_attr("age")[0])  # the raw AoI the slot's cost is paid on
            with th.no_grad():
                obs_t = th.as_tensor(self._last_obs, device=self.device)
                dist = self.policy.get_distribution(obs_t)
                actions = dist.get_actions()
                log_prob = dist.agent_log_prob(actions)
                values = self.policy.agent_values(obs_t)
            actions = actions.cpu().numpy()
            clipped = np.clip(actions, self.action_space.low, self.action_space.high).astype(np.float32)
            rewards = self.agent_rewards(age, sent_mask(clipped, self.capacity))
            new_obs, _, dones, infos = env.step(clipped)
            self.num_timesteps += E
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            for j in np.flatnonzero(dones):  # time limits: bootstrap on the last observation
                final = infos[j].get("terminal_observation")
                if final is not None and infos[j].get("TimeLimit.truncated", False):
                    with th.no_grad():
                        v = self.policy.agent_values(th.as_tensor(final[None], device=self.device))[0]
                    rewards[j] += self.gamma * v.cpu().numpy()
            buf["obs"][t] = self._last_obs
            buf["actions"][t] = actions
            buf["log_prob"][t] = log_prob.cpu().numpy()
            buf["values"][t] = values.cpu().numpy()
            buf["rewards"][t] = rewards
            buf["starts"][t] = self._last_episode_starts
            self._last_obs = new_obs
            self._last_episode_starts = dones
        with th.no_grad():
            last_values = self.policy.agent_values(th.as_tensor(new_obs, device=self.device)).cpu().numpy()
        buf["advantages"], buf["returns"] = agent_gae(
            buf["rewards"], buf["values"], buf["starts"], last_values, dones, self.gamma, self.gae_lambda
        )
        self.agent_rollout = buf
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # -- updates -----------------------------------------------------------------------------------

    def train(self) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip = self.clip_range(self._current_progress_remaining)
        buf = self.agent_rollout
        flat = {k: th.as_tensor(v.reshape(-1, *v.shape[2:]), device=self.device) for k, v in buf.items()}
        n = flat["obs"].shape[0]
        pg_losses, value_losses, entropies, clip_fractions, kls = [], [], [], [], []
        for _ in range(self.n_epochs):
            for idx in th.randperm(n).split(self.batch_size):
                dist = self.policy.get_distribution(flat["obs"][idx])
                log_prob = dist.agent_log_prob(flat["actions"][idx])
                values = self.policy.agent_values(flat["obs"][idx])
                adv = flat["advantages"][idx]
                if self.normalize_advantage and adv.numel() > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                log_ratio = log_prob - flat["log_prob"][idx]
                ratio = th.exp(log_ratio)
                pg_loss = -th.min(adv * ratio, adv * th.clamp(ratio, 1 - clip, 1 + clip)).mean()
                value_loss = F.mse_loss(values, flat["returns"][idx])
                entropy = dist.agent_entropy().mean()
                loss = pg_loss - self.ent_coef * entropy + self.vf_coef * value_loss
                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
                with th.no_grad():
                    kls.append(float(((ratio - 1) - log_ratio).mean()))
                    clip_fractions.append(float(((ratio - 1).abs() > clip).float().mean()))
                pg_losses.append(pg_loss.item())
                value_losses.append(value_loss.item())
                entropies.append(entropy.item())
            self._n_updates += 1
        self.logger.record("train/entropy_loss", -np.mean(entropies))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        self.logger.record("train/approx_kl", np.mean(kls))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record(
            "train/explained_variance", explained_variance(buf["values"].ravel(), buf["returns"].ravel())
        )
        self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
