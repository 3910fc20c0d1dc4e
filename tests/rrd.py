"""Reading Rerun recordings back in tests (rerun.chunk.RrdReader)."""

from __future__ import annotations

from pathlib import Path

from rerun.chunk import RrdReader


def entity_paths(path: str | Path) -> set[str]:
    """Every entity path with data in the recording (leading '/' removed)."""
    return {str(chunk.entity_path).lstrip("/") for chunk in RrdReader(str(path)).stream() if not chunk.is_empty}


def timelines(path: str | Path) -> set[str]:
    names: set[str] = set()
    for chunk in RrdReader(str(path)).stream():
        names.update(chunk.timeline_names)
    return names


def scalar_series(path: str | Path, entity: str) -> list[float]:
    """The values logged as rr.Scalars on one entity, in file order."""
    values: list[float] = []
    for chunk in RrdReader(str(path)).stream():
        if str(chunk.entity_path).lstrip("/") != entity:
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith("scalars") or name.endswith("Scalars:scalars"):
                for row in batch.column(name).to_pylist():
                    if row:
                        values.extend(float(v) for v in row)
    return values
