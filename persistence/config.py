"""Config dataclasses that also accept plain dicts (as pycolmap's options do).

The one home of this mixin: ``persistence`` is the lowest layer, so ``mapping`` and ``reloc``
configs use it too.
"""
from __future__ import annotations

from dataclasses import asdict, fields, is_dataclass
from typing import Any, ClassVar, Mapping, TypeVar

C = TypeVar("C", bound="DictConfig")


class DictConfig:
    """Mixin for ``@dataclass`` configs.

    ``from_dict`` / ``from_any`` take an instance, a mapping or None (the defaults) and reject
    unknown keys, listing the known ones. Fields whose default is itself a ``DictConfig``
    (nested configs, e.g. ``MapConfig.sfm``) accept dicts too.
    """

    _error: ClassVar[type[Exception]] = ValueError
    _what: ClassVar[str] = "option"

    @classmethod
    def from_dict(cls: type[C], d: Mapping[str, Any] | C | None) -> C:
        if d is None:
            return cls()
        if isinstance(d, cls):
            return d
        if not isinstance(d, Mapping):
            raise cls._error(f"{cls._what}s: expected a mapping or {cls.__name__}, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - known
        if unknown:
            raise cls._error(f"unknown {cls._what}(s) {sorted(unknown)}; known: {sorted(known)}")
        d = dict(d)
        for f in fields(cls):  # type: ignore[arg-type]
            sub = _nested_type(cls, f.name)
            if sub is not None and f.name in d and not isinstance(d[f.name], sub):
                d[f.name] = sub.from_dict(d[f.name])
        return cls(**d)

    from_any = from_dict

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)  # type: ignore[call-overload]


def _nested_type(cls: type, name: str) -> type[DictConfig] | None:
    """The DictConfig type of field ``name`` when its default is one (default_factory)."""
    f = cls.__dataclass_fields__[name]  # type: ignore[attr-defined]
    factory = f.default_factory  # type: ignore[misc]
    if isinstance(factory, type) and issubclass(factory, DictConfig) and is_dataclass(factory):
        return factory
    return None
