"""corridor up --mix: one agent type per agent process, the type passed to each."""

from __future__ import annotations

import argparse

from corridor.cli.up import agent_command, agent_groups, agent_type_of


def test_processes_never_mix_types() -> None:
    args = argparse.Namespace(
        agents=6, agents_per_process=4, agent_fault=[], fleet="default", map="hall", seed=0, resolution=None,
        mix_counts=(("small", 4), ("large", 2)), agent_types=None,
    )  # fmt: skip
    assert [agent_type_of(args, n) for n in range(1, 7)] == ["small"] * 4 + ["large"] * 2
    groups = agent_groups(args)
    assert groups == [(1, 4), (5, 2)]
    for first, count in groups:
        command = agent_command(args, "r", 7447, first=first, count=count)
        assert command[command.index("--type") + 1] == ("small" if first == 1 else "large")
    # without --mix every agent is a `sim`
    plain = argparse.Namespace(agents=2, agents_per_process=None, agent_fault=[], fleet="default", map="hall", seed=0,
                               resolution=None)  # fmt: skip
    assert agent_type_of(plain, 2) == "sim"
    assert "--agent-types" not in agent_command(plain, "r", 7447, first=1, count=1)
