"""The point store: one JSON file per finished point, so that a study resumes and shares its points."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from .grid import POINT_SCHEMA, Point


class PointStore:
    """One JSON file per finished point under ``root`` (``<key>.json``), written atomically."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / f"{key}.json"

    def load(self, point: Point) -> dict | None:
        """The stored record of ``point``, or None (missing, unreadable or of another schema)."""
        try:
            rec = json.loads(self.path(point.key).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(rec, dict) or rec.get("key") != point.key or rec.get("schema") != POINT_SCHEMA:
            return None
        return {**rec, "case": point.case, "params": point.params}  # this study's names for it

    def save(self, point: Point, result: dict) -> dict:
        """Store a finished point (result of run_point) and return the record."""
        rec = dict(
            schema=POINT_SCHEMA,
            key=point.key,
            case=point.case,
            params=point.params,
            seed=point.seed,
            duration=point.duration,
            **result,
            scene=point.scene,
        )
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.path(point.key).with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(jsonable(rec)))
        os.replace(tmp, self.path(point.key))  # a study killed mid-write leaves no half file
        return rec


def jsonable(obj: Any) -> Any:
    """NaN and infinity as None (strict JSON), numpy scalars as Python ones."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        return jsonable(obj.item())
    return obj
