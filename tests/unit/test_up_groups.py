"""corridor up: agents packed into `corridor agent --count` processes; a faulty one alone."""

from __future__ import annotations

import argparse

from corridor.cli.up import agent_command, agent_groups


def args(agents: int, per: int | None = None, faults: tuple[str, ...] = ()) -> argparse.Namespace:
    return argparse.Namespace(
        agents=agents, agents_per_process=per, agent_fault=list(faults), fleet="default", map="hall", seed=0,
        resolution=None,
    )  # fmt: skip


def test_small_fleets_get_a_process_each_and_large_ones_are_packed() -> None:
    assert agent_groups(args(3)) == [(1, 1), (2, 1), (3, 1)]
    assert agent_groups(args(200)) == [(1, 50), (51, 50), (101, 50), (151, 50)]
    assert agent_groups(args(7, per=3)) == [(1, 3), (4, 3), (7, 1)]
    groups = agent_groups(args(120))
    assert sum(count for _, count in groups) == 120 and len(groups) == 3


def test_a_faulty_agent_runs_alone_with_its_fault() -> None:
    a = args(10, per=5, faults=("r4=delay:3:5",))
    groups = agent_groups(a)
    assert groups == [(1, 3), (4, 1), (5, 5), (10, 1)]
    command = agent_command(a, "r", 7447, first=4, count=1)
    assert command[command.index("--fault") + 1] == "delay:3:5"
    assert command[command.index("--first") + 1] == "4" and command[command.index("--count") + 1] == "1"
    assert "--fault" not in agent_command(a, "r", 7447, first=5, count=5)
