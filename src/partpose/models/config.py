"""Shared helpers of the networks' frozen dataclass configs (saved in every checkpoint as plain dicts)."""

from __future__ import annotations

import dataclasses


class ConfigMixin:
    """``replace(**kw)``, ``to_dict()`` and ``from_dict(d)`` (unknown keys ignored, lists back to tuples) for a
    frozen dataclass config."""

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})
