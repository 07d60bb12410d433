"""Solve the exact optimum of every small task of the shipped benchmark suites and write
``matbp_envs/evaluation/suites/optima.json``, which ``matbp benchmark`` reads as those tasks'
yardstick (relative value iteration over the age state, reduced by the symmetry within a type:
``matbp_envs.theory.optimal``; docs/theory.md, "The exact optimum").

    python benchmarks/suite_optima.py            # about a minute and 2 GB of memory
    python benchmarks/suite_optima.py --check    # solve again and compare with the file

Each entry gives the optimum g_M of the chain capped at M (the midpoint of the RVI bracket), the
bracket, the truncation bound (the optimum with the envs' cap is in [lower, upper + truncation])
and M, the largest cap up to 4 N / C + 8 whose reduced chain has at most 2,000,000 states.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from matbp_envs.evaluation.benchmark import OPTIMA_FILE, OPTIMUM_STATES, load_suite, network_digest, suite_names
from matbp_envs.theory.optimal import optimal_solution

OUT = Path(__file__).resolve().parents[1] / "matbp_envs" / "evaluation" / "suites" / OPTIMA_FILE

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--check", action="store_true", help="solve again and compare with the file (exit 1 if it differs)")
args = parser.parse_args()

entries = []
for name in suite_names():
    for task in load_suite(name).tasks:
        if not task.optimum:
            continue
        net = task.network()
        t = time.perf_counter()
        sol = optimal_solution(net, max_states=OPTIMUM_STATES)
        seconds = time.perf_counter() - t
        entries.append(
            {
                "suite": name,
                "task": task.name,
                "network": net.describe(),
                "network_sha256": network_digest(net),
                "optimum": sol.average_cost,
                "bounds": list(sol.bounds),
                "truncation_bound": sol.truncation_bound,
                "upper_bound": sol.upper_bound,
                "max_age": sol.max_age,
                "env_max_age": sol.env_max_age,
                "n_states": sol.n_states,
                "iterations": sol.iterations,
            }
        )
        print(
            f"{name} {task.name}: OPT = {sol.average_cost:.10g} in [{sol.bounds[0]:.10g}, {sol.upper_bound:.10g}] "
            f"(cap M = {sol.max_age}, {sol.n_states} states, {seconds:.0f} s)",
            flush=True,
        )
data = {"method": "relative value iteration, matbp_envs.theory.optimal", "optima": entries}
text = json.dumps(data, indent=1) + "\n"
if args.check:
    same = OUT.is_file() and json.loads(OUT.read_text()) == json.loads(text)
    print(f"{OUT.name}: {'the same' if same else 'differs'}")
    sys.exit(0 if same else 1)
OUT.write_text(text)
print(f"wrote {OUT}")
