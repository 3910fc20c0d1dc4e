"""Missions on reserved trajectories, pure (DESIGN §3.7-3.8): the public names in one place.

The code lives along its seams: docks in `traffic.docks`, motion timing in `traffic.motion` (the one
trajectory model), the dispatcher state machine in `traffic.dispatcher`; the synchronous traffic
core that owns them all is `traffic.controller`.
"""

from __future__ import annotations

from corridor.traffic.dispatcher import AgentStatus, Dispatch, Dispatcher, MissionParams
from corridor.traffic.docks import DOCK_CLEARANCE_SHARE, add_docks
from corridor.traffic.motion import HOLD_BACK_SHARE, KNOT_SPACING_M, trajectory_of

__all__ = [
    "DOCK_CLEARANCE_SHARE",
    "HOLD_BACK_SHARE",
    "KNOT_SPACING_M",
    "AgentStatus",
    "Dispatch",
    "Dispatcher",
    "MissionParams",
    "add_docks",
    "trajectory_of",
]
