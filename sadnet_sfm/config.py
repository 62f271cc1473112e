"""Configuration helpers: frozen dataclasses that reject unknown keys."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def from_dict(cls: type[T], values: dict[str, Any] | None) -> T:
    """Build the frozen dataclass ``cls`` from ``values``; unknown keys raise ValueError."""
    values = dict(values or {})
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for {cls.__name__}; valid options: {sorted(names)}"
        )
    return cls(**values)


def to_dict(conf: Any) -> dict[str, Any]:
    """Plain-JSON view of a (nested) dataclass configuration."""
    return json.loads(json.dumps(dataclasses.asdict(conf), default=str))


def write_config(conf: Any, path: Path) -> None:
    """Write the resolved configuration next to the outputs."""
    Path(path).write_text(json.dumps(to_dict(conf), indent=2) + "\n")
