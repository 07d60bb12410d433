#!/usr/bin/env python
"""One episode of the ``consensus_v0`` game (PettingZoo parallel API) under the mean-field
equilibrium (MFE) controller, with the base station scheduling by MATB-P.

    python examples/consensus_first_episode.py
    python examples/consensus_first_episode.py --n-agents 900 --horizon 500

Each agent observes its decoder's estimate Z (n values), its AoI, k / horizon and its type
(one-hot), and applies a control U. The MFE solver may warn (``AssumptionWarning``) that the
paper's sufficient contraction condition fails on the paper preset; the equilibrium is computed all
the same.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from matbp_envs import consensus_v0
from matbp_envs.policies.controllers import make_controller
from matbp_envs.theory.mfe import AssumptionWarning


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-agents", type=int, default=90, help="N (default: %(default)s)")
    p.add_argument("--capacity-ratio", type=float, default=0.45, help="alpha = C / N (default: %(default)s)")
    p.add_argument("--erasure", type=float, default=0.2, help="erasure probability p (default: %(default)s)")
    p.add_argument("--horizon", type=int, default=100, help="slots per episode (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="episode seed (default: %(default)s)")
    args = p.parse_args(argv)

    game = consensus_v0.parallel_env(
        n_agents=args.n_agents, capacity_ratio=args.capacity_ratio, erasure_prob=args.erasure, horizon=args.horizon
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)  # see the module docstring
        mfe = make_controller("mfe", game.network, game.horizon)
    n = game.n  # the state dimension: the observation is [Z (n), AoI, k / horizon, one-hot type]
    observations, infos = game.reset(seed=args.seed)
    total, deliveries, k = 0.0, 0, 0
    while game.agents:
        actions = {a: mfe.act_one(o[:n], int(np.argmax(o[n + 2 :])), k) for a, o in observations.items()}
        observations, rewards, terminations, truncations, infos = game.step(actions)
        total += sum(rewards.values())
        deliveries += next(iter(infos.values()), {}).get("deliveries", 0)
        k += 1
    print(f"{game.network.describe()}")
    print(f"{k} slots, {deliveries / k:.1f} deliveries per slot (C = {game.network.capacity})")
    print(f"MFE controller: cost per agent and slot {-total / (k * game.network.n_agents):.2f}")
    game.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
