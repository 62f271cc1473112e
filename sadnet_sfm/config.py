"""Configuration helpers: frozen dataclasses that reject unknown keys."""

from __future__ import annotations

import dataclasses
import enum
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

if hasattr(enum, "StrEnum"):
    StrEnum = enum.StrEnum
else:  # Python 3.10

    class StrEnum(str, enum.Enum):  # type: ignore[no-redef]
        """A mode whose members are their string values (``enum.StrEnum`` of 3.11)."""

        def __str__(self) -> str:
            return str(self.value)


def _dataclass_in(annotation: Any) -> type | None:
    """The dataclass a field annotation names (``X`` or ``X | None``), else None."""
    if dataclasses.is_dataclass(annotation):
        return annotation  # type: ignore[return-value]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        for arg in typing.get_args(annotation):
            if dataclasses.is_dataclass(arg):
                return arg  # type: ignore[return-value]
    return None


def from_dict(cls: type[T], values: dict[str, Any] | None, where: str = "") -> T:
    """Build the frozen dataclass ``cls`` from a nested dict: a dict given for a field whose
    type is a dataclass is built the same way; an unknown key at any depth raises ValueError
    naming its path (``where`` is the path of ``values``)."""
    values = dict(values or {})
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - names)
    if unknown:
        at = f" at {where!r}" if where else ""
        raise ValueError(f"unknown option(s) {unknown} for {cls.__name__}{at}; "
                         f"valid options: {sorted(names)}")
    try:
        hints = typing.get_type_hints(cls)
    except (NameError, TypeError):  # an annotation only a type checker resolves
        hints = {}
    for key, value in values.items():
        sub = _dataclass_in(hints.get(key)) if isinstance(value, dict) else None
        if sub is not None:
            values[key] = from_dict(sub, value, f"{where}.{key}" if where else key)
    return cls(**values)


def to_dict(conf: Any) -> dict[str, Any]:
    """Plain-JSON view of a (nested) dataclass configuration."""
    return json.loads(json.dumps(dataclasses.asdict(conf), default=str))


def write_config(conf: Any, path: Path) -> None:
    """Write the resolved configuration next to the outputs."""
    Path(path).write_text(json.dumps(to_dict(conf), indent=2) + "\n")
