"""corridor: central traffic control for fleets of mobile robots.

The public API a user scripts against (everything else is internal and may move):

    import corridor
    ws = corridor.load_workspace("hall")               # a built-in map, or a .map/.png/.yaml file
    planner = corridor.build_planner(ws)                # area of navigation + safe and fast roadmaps
    path = planner.plan((2.0, 2.0), (40.0, 28.0), mode="safe")

and the messages of the wire protocol (`corridor.Scan`, `corridor.AgentState`, ...), with
`corridor.encode` / `corridor.decode` for their msgpack form.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from corridor.maps import load_workspace
from corridor.protocol.codec import decode, encode
from corridor.protocol.errors import ProtocolError
from corridor.protocol.messages import (
    AgentState,
    HostStatus,
    MoveCommand,
    PlanCommand,
    PlanReply,
    PlanRequest,
    ReservationsReply,
    ReservationsRequest,
    Scan,
    StopCommand,
)
from corridor.traffic.single_agent import PlannedPath, Planner, build_planner
from corridor.traffic.world import Workspace, WorkspaceError

try:
    __version__ = version("corridor")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = [
    "AgentState",
    "HostStatus",
    "MoveCommand",
    "PlanCommand",
    "PlanReply",
    "PlanRequest",
    "PlannedPath",
    "Planner",
    "ProtocolError",
    "ReservationsReply",
    "ReservationsRequest",
    "Scan",
    "StopCommand",
    "Workspace",
    "WorkspaceError",
    "__version__",
    "build_planner",
    "decode",
    "encode",
    "load_workspace",
]
