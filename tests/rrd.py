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


def _blueprint_batches(path: str | Path) -> list[tuple[str, dict[str, list[object]]]]:
    reader = RrdReader(str(path))
    rows: list[tuple[str, dict[str, list[object]]]] = []
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            columns = {n: batch.column(n).to_pylist() for n in batch.schema.names if ":" in n}
            rows.append((str(chunk.entity_path), columns))
    return rows


def blueprint_views(path: str | Path) -> dict[str, str]:
    """The views of the recording's blueprint(s): display name -> class ("3D", "2D", "TimeSeries",
    "TextLog", "TextDocument"); empty when the file has no blueprint."""
    views: dict[str, str] = {}
    for _, columns in _blueprint_batches(path):
        names = columns.get("ViewBlueprint:display_name")
        kinds = columns.get("ViewBlueprint:class_identifier")
        if names and kinds:
            for name, kind in zip(names, kinds, strict=True):
                views[str(name[0])] = str(kind[0])  # type: ignore[index]
    return views


def blueprint_value(path: str | Path, component: str) -> list[object]:
    """Every value of one blueprint component (e.g. "TimePanelBlueprint:timeline")."""
    values: list[object] = []
    for _, columns in _blueprint_batches(path):
        for row in columns.get(component, []):
            values.extend(row if isinstance(row, list) else [row])
    return values


def hidden_entities(path: str | Path) -> set[str]:
    """Entities the blueprint hides in a view (EntityBehavior visible = false)."""
    hidden: set[str] = set()
    for entity, columns in _blueprint_batches(path):
        for row in columns.get("EntityBehavior:visible", []):
            if row in ([False], False):
                inner = entity.split("/ViewContents/overrides/", 1)[-1].rsplit("/visualizers", 1)[0]
                hidden.add(inner)
    return hidden


def chunk_count(path: str | Path) -> int:
    return sum(1 for _ in RrdReader(str(path)).stream())


def entity_timelines(path: str | Path, entity: str) -> set[str]:
    """The timelines the data of one entity is logged on ("static" when it is static)."""
    names: set[str] = set()
    for chunk in RrdReader(str(path)).stream():
        if str(chunk.entity_path).lstrip("/") == entity and not chunk.is_empty:
            found = set(chunk.timeline_names)
            names.update(found or {"static"})
    return names


def component_values(path: str | Path, entity: str, component: str) -> list[object]:
    """Every value of one component (e.g. "Points3D:colors") logged on one entity, in file order."""
    values: list[object] = []
    for chunk in RrdReader(str(path)).stream():
        if str(chunk.entity_path).lstrip("/") != entity:
            continue
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            for row in batch.column(component).to_pylist():
                if row:
                    values.extend(row)
    return values


def archetypes(path: str | Path, entity: str) -> set[str]:
    """The archetypes logged on one entity ("Points3D", "LineStrips3D", "GridMap", ...)."""
    names: set[str] = set()
    for chunk in RrdReader(str(path)).stream():
        if str(chunk.entity_path).lstrip("/") == entity:
            names.update(n.split(":", 1)[0] for n in chunk.to_record_batch().schema.names if ":" in n)
    return names
