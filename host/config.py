"""Host configuration: one frozen value, built by the CLI from its flags."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from corridor.host.fleet import FleetConfig
from corridor.traffic.exploration import ExplorationConfig


@dataclass(frozen=True, slots=True, kw_only=True)
class HostConfig:
    fleet: str = "default"
    expected_agents: int = 6
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    round_timeout_s: float = 5.0  # a round waits this long for the live agents' scans, no longer
    startup_timeout_s: float = 30.0  # wait for `expected_agents` tokens, then start with those present
    status_period_s: float = 1.0
    min_round_s: float = 0.0  # pace: a round lasts at least this long (watching a run live, tests)
    missions: FleetConfig = field(default_factory=FleetConfig)  # missions_per_agent = 0: explore only
    state_dir: str | None = None  # persist (and resume from) here
    claim_timeout_s: float = 1.0  # how long the host asks for another host's token before claiming the fleet
    map_source: Literal["explored", "truth"] = "explored"  # truth: skip exploration (benchmarks)
