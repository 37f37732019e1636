"""Config dataclasses that also accept plain dicts (as pycolmap's options do)."""
from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any, ClassVar, TypeVar

C = TypeVar("C", bound="DictConfig")


class DictConfig:
    """Mixin for ``@dataclass`` configs: ``from_dict`` rejects unknown keys, listing the known ones."""

    _error: ClassVar[type[ValueError]] = ValueError
    _what: ClassVar[str] = "option"

    @classmethod
    def from_dict(cls: type[C], d: dict[str, Any] | C | None) -> C:
        if d is None:
            return cls()
        if isinstance(d, cls):
            return d
        known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - known
        if unknown:
            raise cls._error(f"unknown {cls._what}(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)  # type: ignore[call-overload]
