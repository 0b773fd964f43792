"""Frozen training-config dataclasses to and from JSON-ready dicts (one rule for every run).

Tuples become lists in JSON; `from_dict` turns a list back into a tuple for every field
whose default is a tuple, and refuses unknown field names so a config saved by another
version fails with a message that names the fields instead of being silently ignored.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T", bound="JsonConfig")


class JsonConfig:
    """Mixin for frozen dataclasses whose fields are JSON scalars or tuples of them."""

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls: type[T], d: dict[str, Any]) -> T:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(fields)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(fields[k].default, tuple) and isinstance(v, list) else v
              for k, v in d.items()}
        return cls(**kw)
