"""Reading agent-type files: the I/O half of `corridor.traffic.agent_types` (which stays pure).

A file (YAML `.yaml`/`.yml` or JSON `.json`) holds `types:`, a mapping of type name to its fields;
any field left out comes from the type named by `base` (default: the built-in `sim`):

    types:
      small:
        radius_m: 0.2
        motion: {v_max_mps: 1.2, accel_mps2: 1.0, decel_mps2: 1.0, turn_time_s: 1.0}
      large:
        base: small
        radius_m: 0.4
        sensor: {range_noise_m: 0.02, corner_echo_prob: 0.2}   # SonarConfig fields
        k_sigma: 3

The file's types are added to the built-in ones (`sim`, `small`, `large`), overriding same names.

Error handling: raises AgentTypeError naming the file and what was wrong (missing, unreadable,
not YAML/JSON, a bad field); never returns a partial set of types.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from corridor.traffic.agent_types import BUILTIN_TYPES, AgentSpec, AgentTypeError, specs_from_mapping

__all__ = ["load_agent_types"]


def load_agent_types(path: str | Path | None) -> dict[str, AgentSpec]:
    """The built-in types plus (when `path` is given) those of the file."""
    if path is None:
        return dict(BUILTIN_TYPES)
    file = Path(path)
    if not file.is_file():
        raise AgentTypeError(f"agent-type file {str(file)!r} does not exist or is not a file")
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise AgentTypeError(f"agent-type file {str(file)!r} cannot be read: {error}") from None
    document: Any
    if file.suffix.lower() == ".json":
        try:
            document = json.loads(text)
        except json.JSONDecodeError as error:
            raise AgentTypeError(f"agent-type file {str(file)!r} is not valid JSON: {error}") from None
    elif file.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            document = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise AgentTypeError(f"agent-type file {str(file)!r} is not valid YAML: {error}") from None
    else:
        raise AgentTypeError(f"agent-type file {str(file)!r}: use .yaml, .yml or .json")
    try:
        return specs_from_mapping(document)
    except AgentTypeError as error:
        raise AgentTypeError(f"agent-type file {str(file)!r}: {error}") from None
