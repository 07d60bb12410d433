"""The model: validated, frozen parameters of agent types and networks (no RNG, no gymnasium)."""

from matbp_envs.model.network import (
    PRESETS,
    AgentType,
    Network,
    check_game_dims,
    counts_from_shares,
    make_network,
    paper_types,
    resolve_network,
)
from matbp_envs.model.typefile import TypeSet, preset_file, read_types, type_records, types_from_records
from matbp_envs.model.validation import (
    check_choice,
    check_int,
    check_int_sequence,
    check_real,
    check_real_array,
    check_seed,
    holds_bool,
    renamed_attribute,
    renamed_keyword,
)

__all__ = [
    "AgentType",
    "Network",
    "PRESETS",
    "make_network",
    "resolve_network",
    "paper_types",
    "check_game_dims",
    "counts_from_shares",
    "TypeSet",
    "read_types",
    "types_from_records",
    "type_records",
    "preset_file",
    "check_choice",
    "check_int",
    "check_int_sequence",
    "check_real",
    "check_real_array",
    "check_seed",
    "holds_bool",
    "renamed_attribute",
    "renamed_keyword",
]
