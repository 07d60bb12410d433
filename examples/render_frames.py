#!/usr/bin/env python
"""Draw frames of both envs (``render_mode="rgb_array"``) and save them as PNG files (needs
matplotlib: ``pip install -e ".[plot]"``).

    python examples/render_frames.py --out frames

A frame is a ``uint8`` array of shape (height, width, 3) drawn with numpy, so any image library
saves it; ``gymnasium.wrappers.RecordVideo`` turns the scheduling env's frames into a video (needs
the ``video`` extra).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

import matbp_envs  # noqa: F401 (registers matbp/Scheduling-v0)
from matbp_envs import consensus_v0, make_scheduler


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("frames"), help="output folder (default: %(default)s)")
    p.add_argument("--slots", type=int, default=20, help="slots stepped before the frame (default: %(default)s)")
    args = p.parse_args(argv)
    import matplotlib.pyplot as plt  # the plot extra

    args.out.mkdir(parents=True, exist_ok=True)

    env = gym.make("matbp/Scheduling-v0", n_agents=60, capacity=15, horizon=args.slots, render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    whittle = make_scheduler("whittle", env.unwrapped.network)
    for _ in range(args.slots):
        obs, reward, terminated, truncated, info = env.step(whittle.act(obs))
    frame = env.render()
    plt.imsave(args.out / "scheduling.png", frame)
    print(f"{args.out / 'scheduling.png'}: {frame.shape}")

    game = consensus_v0.parallel_env(n_agents=60, capacity_ratio=0.45, horizon=args.slots, render_mode="rgb_array")
    observations, infos = game.reset(seed=0)
    zero = np.zeros(game.action_space(game.agents[0]).shape, np.float32)  # zero control, for the picture
    for _ in range(args.slots):
        observations, *_ = game.step({a: zero for a in game.agents})
    frame = game.render()
    plt.imsave(args.out / "consensus.png", frame)
    print(f"{args.out / 'consensus.png'}: {frame.shape}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
