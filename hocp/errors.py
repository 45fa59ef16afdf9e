"""The hocp exception hierarchy (DESIGN.md, house style 5)."""
from __future__ import annotations

__all__ = ["HocpError", "SpecError", "DimensionError", "SolverError", "ModelError"]


class HocpError(Exception):
    """Base class of every error hocp raises on purpose."""


class DimensionError(HocpError, ValueError):
    """A declared object has the wrong shape; the message names it and both shapes."""


class SpecError(HocpError, ValueError):
    """A problem spec is malformed. ``path`` is the YAML key path, e.g. ``plant.B[1][0]``."""

    def __init__(self, path: str, message: str):
        self.path = path
        self.detail = message
        super().__init__(f"{path}: {message}" if path else message)


class ModelError(HocpError, ValueError):
    """The declared model evaluates to non-finite values (``part``: plant a, plant B, task h,
    cost q, cost terminal), typically from a parameter such as a zero mass or length."""

    def __init__(self, part: str, message: str):
        self.part = part
        super().__init__(f"{part}: {message}")


class SolverError(HocpError, RuntimeError):
    """A numerical solver failed and no documented fallback applies."""
