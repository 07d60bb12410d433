#!/usr/bin/env python
"""What an agent-wise scheduling policy learned, and how it trained (one PNG).

Left: the learned score logit h (the mean score is (1 + tanh h) / 2) of one agent against its AoI,
per type, beside the Whittle index of the same type, log(W / lambda) (lambda is the relaxed
problem's multiplier), and beside the model's prior (``MODEL-prior.zip``, the imitation PPO started
from) when there is one. A ranking is all a scheduler's scores mean, so each policy's curves are
normalised alike: min-max over all types and the AoIs 1..max drawn (AoI 0 is never sent). The
agent is placed in a typical population: a state of a Whittle run on the training network.
Middle: the training curve (the mean cost of each rollout over LB against env steps; the thin
line per rollout, the thick one a moving mean over 8) with the gaps of the reference schedulers
of the model's final evaluation as lines (those within 10% of LB). With ``--consensus MODEL`` a
third panel gives the consensus controller's curve over the MFE controller's cost (log scale).

    python baselines/learned_scores.py docs/models/agentwise_N100.zip --out docs/figures/learned_scores.png
"""

from __future__ import annotations

import argparse
import sys

from matbp_envs.cli.args import Parser, int_arg, require_modules


def parse_args(argv=None):
    p = Parser(
        prog="learned_scores.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("model", help="an agent-wise scheduling model (PATH.zip with PATH.json)")
    p.add_argument("--out", default="docs/figures/learned_scores.png", help="the PNG")
    p.add_argument("--max-age", type=int_arg(1), default=25, help="largest AoI drawn")
    p.add_argument("--consensus", metavar="MODEL", help="a consensus model whose training curve is drawn too")
    args = p.parse_args(argv)
    require_modules(p, ("stable_baselines3", "torch", "matplotlib"))
    return args


def learned_logits(model, network, normalization, max_age: int, ages, seed: int = 0):
    """h of a probe agent of every type at every AoI in ``ages``, in a state of a Whittle run."""
    import numpy as np
    import torch

    from matbp_envs.core.observations import SchedulingObservation
    from matbp_envs.core.scheduling import SchedulingModel
    from matbp_envs.policies.schedulers import Whittle

    last = {}
    SchedulingModel(network, max_age=max_age).rollout(
        Whittle(network, max_age), 300, [seed], on_slot=lambda k, a: last.update(age=a.copy())
    )
    age = last["age"]
    obs = normalization.observation(SchedulingObservation(network)(age))[0]  # (N, F)
    probes = np.repeat(obs[None], network.n_types * len(ages), axis=0)
    for k in range(network.n_types):
        for j, tau in enumerate(ages):
            row = probes[k * len(ages) + j, 0]
            row[:] = 0.0
            row[0] = normalization.observation(np.array([[[tau] + [0.0] * network.n_types]]))[0, 0, 0]
            row[1 + k] = 1.0
    with torch.no_grad():
        h = model.policy.logits(torch.as_tensor(probes))[:, 0].numpy()
    return h.reshape(network.n_types, len(ages))


def normalised(h):
    """Min-max over every type and the AoIs from 1 on (the order, which is what a ranking uses, is kept)."""
    lo, hi = h[:, 1:].min(), h[:, 1:].max()
    return (h - lo) / max(hi - lo, 1e-12)


def scores_panel(ax, model_file, meta, max_ages) -> None:
    """The learned scores of every type against the Whittle index (and the prior's, if saved);
    ``meta``: the model's sidecar."""
    import numpy as np
    from stable_baselines3 import PPO

    from matbp_envs.envs.scheduling_wrappers import SchedulingNormalization
    from matbp_envs.integrations.agentwise import is_agentwise, whittle_logits
    from matbp_envs.integrations.artifacts import model_path, network_from_dict

    model = PPO.load(model_path(model_file), device="cpu")
    if not is_agentwise(model):
        raise SystemExit(f"learned_scores.py: error: {model_file} is not an agent-wise policy")
    network = network_from_dict(meta["network"])
    normalization = SchedulingNormalization.from_dict(meta["normalization"])
    max_age = int(meta["env"]["max_age"])
    ages = np.arange(max_ages + 1)
    h = learned_logits(model, network, normalization, max_age, ages)
    whittle = whittle_logits(network, max_age, scale=1e3)[:, ages]  # a large scale: never clipped
    prior_path = model_path(model_file).with_name(model_path(model_file).stem + "-prior.zip")
    prior = None
    if prior_path.is_file():
        prior = learned_logits(PPO.load(prior_path, device="cpu"), network, normalization, max_age, ages)
    for k, t in enumerate(network.types):
        ax.plot(ages[1:], normalised(h)[k, 1:], color=f"C{k}", lw=2, label=f"learned, {t.name}")
        ax.plot(ages[1:], normalised(whittle)[k, 1:], color=f"C{k}", ls="--", lw=1, label=f"Whittle, {t.name}")
        if prior is not None:
            ax.plot(ages[1:], normalised(prior)[k, 1:], color=f"C{k}", ls=":", lw=1, label=f"prior, {t.name}")
    ax.set_xlabel("AoI tau")
    ax.set_ylabel("normalised score (min-max over types and AoIs)")
    ax.set_title(f"scores at {network.describe().split(' (')[0]}", fontsize=10)
    ax.legend(fontsize=7)


def curve(ax, meta, yardstick, refs, title, unit) -> None:
    """A sidecar's training curve in units of ``yardstick``, with the references as lines."""
    import numpy as np

    c = meta.get("training", {}).get("curve")
    if not c:
        ax.text(0.5, 0.5, "no training curve in the sidecar", ha="center", transform=ax.transAxes)
        return
    x, y = np.asarray(c["steps"]) / 1e3, np.asarray(c["rollout_cost"]) / yardstick
    ax.plot(x, y, lw=0.6, color="C0", alpha=0.4)
    k = min(8, len(y))
    ax.plot(x[k - 1 :], np.convolve(y, np.ones(k) / k, "valid"), lw=2, color="C0", label="rollout (stochastic)")
    warmup = meta["training"].get("args", {}).get("critic_warmup") or 0
    if warmup:
        ax.axvspan(0, warmup / 1e3, color="0.9", zorder=0, label="actor frozen")
    for k, (name, value) in enumerate(refs):
        ax.axhline(value, color=f"C{k + 1}", ls="--", lw=1, label=name)
    ax.set_xlabel(f"{unit} (thousands)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)


def main(argv=None) -> int:
    args = parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matbp_envs.integrations.artifacts import read_artifact

    panels = 3 if args.consensus else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, 4.0))
    meta = read_artifact(args.model, "scheduling")
    scores_panel(axes[0], args.model, meta, args.max_age)
    ev = meta.get("evaluation", {})
    refs = [
        (r["policy"], 1 + r["gap_to_bound"] / 100)
        for r in ev.get("results", [])
        if r["policy"] not in ("ppo",) and abs(r["gap_to_bound"]) < 10
    ]
    curve(axes[1], meta, ev.get("lower_bound", 1.0), refs, "scheduling training", "env steps")
    axes[1].set_ylabel("cost / LB")
    if args.consensus:
        cmeta = read_artifact(args.consensus, "consensus")
        rows = cmeta.get("evaluation", {}).get("results", [])
        mfe = next((r["mean_cost"] for r in rows if r.get("controller") == "mfe"), None)
        if mfe is None:
            raise SystemExit("learned_scores.py: error: the consensus sidecar has no MFE evaluation")
        crefs = [
            (r["controller"], r["mean_cost"] / mfe)
            for r in rows
            if r.get("controller") not in ("ppo",) and r["mean_cost"] / mfe < 5
        ]
        curve(axes[2], cmeta, mfe, crefs, "consensus training", "agent-steps")
        axes[2].set_yscale("log")
        axes[2].set_ylabel("cost / MFE controller's cost")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
