"""The flag helpers shared by the CLI and the training scripts."""

import json

import pytest

from matbp_envs.cli.args import Parser, add_network_flags, check_network_flags, recorded_flags

NETWORK_FLAGS = {"preset", "types", "erasure", "n_agents", "capacity", "capacity_ratio"}


@pytest.mark.parametrize("argv", [[], ["--n-agents", "10", "--erasure", "0.1,0.2,0.4"]])
def test_recorded_flags_are_the_flags_and_nothing_else(argv):
    p = Parser(prog="t")
    add_network_flags(p, n_agents=100, capacity_ratio=0.45)
    args = p.parse_args(argv)
    check_network_flags(p, args, default_ratio=0.45)
    flags = recorded_flags(args)
    assert set(flags) == NETWORK_FLAGS  # the parser's bookkeeping (a function, a marker) left out
    assert json.loads(json.dumps(flags)) == flags
    assert flags["n_agents"] == (10 if argv else 100)
    assert flags["erasure"] == ([0.1, 0.2, 0.4] if argv else None)
    assert flags["capacity_ratio"] == 0.45


def test_recorded_flags_keep_a_types_file_as_its_text(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text("[[types]]\nA = 0.5\nB = 0.1\nC_W = 1.0\ncount = 3\n")
    p = Parser(prog="t")
    add_network_flags(p)
    args = p.parse_args(["--types", str(f)])
    check_network_flags(p, args, default_ratio=0.25)
    flags = recorded_flags(args)
    assert flags["n_agents"] == 3
    assert isinstance(flags["types"], str) and flags["types"] == str(args.types)
