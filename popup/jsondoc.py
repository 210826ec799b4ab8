"""Typed, path-reporting access to a parsed JSON document: the one reader behind every Popup format.

:class:`JsonDoc` wraps a value and its JSON path; every accessor either
returns a value of the asked type or raises :class:`~popup.errors.InputError`
naming the file and the path (``targets[2].dimensions.length``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from .errors import InputError


class JsonDoc:
    """Typed access to a JSON value that reports the JSON path on failure."""

    def __init__(self, file: Path | None, value: Any, path: str = ""):
        self.file, self.value, self.path = file, value, path

    def fail(self, message: str) -> InputError:
        return InputError(self.file, self.path or "$", message)

    def __getitem__(self, key: str | int) -> JsonDoc:
        sub = f"{self.path}.{key}" if isinstance(key, str) else f"{self.path}[{key}]"
        if isinstance(key, str):
            if not isinstance(self.value, dict):
                raise self.fail("expected an object")
            if key not in self.value:
                raise InputError(self.file, sub.lstrip("."), "missing field")
            return JsonDoc(self.file, self.value[key], sub.lstrip("."))
        return JsonDoc(self.file, self.value[key], sub)

    def get(self, key: str) -> JsonDoc | None:
        if not isinstance(self.value, dict):
            raise self.fail("expected an object")
        if key not in self.value or self.value[key] is None:
            return None
        return self[key]

    def items(self) -> list[JsonDoc]:
        if not isinstance(self.value, list):
            raise self.fail("expected a list")
        return [self[i] for i in range(len(self.value))]

    def str(self) -> str:
        if not isinstance(self.value, str) or not self.value:
            raise self.fail("expected a non-empty string")
        return self.value

    def number(self, positive: bool = False, nonnegative: bool = False) -> float:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(f"expected a number, found {json_type(v)}")
        if not math.isfinite(v):
            raise self.fail(f"expected a finite number, found {v}")
        if positive and v <= 0:
            raise self.fail(f"expected a positive number, found {v}")
        if nonnegative and v < 0:
            raise self.fail(f"expected a non-negative number, found {v}")
        return float(v)

    def integer(self) -> int:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(f"expected an integer, found {json_type(v)}")
        return v

    def point(self) -> list[float]:
        items = self.items()
        if len(items) != 2:
            raise self.fail("expected a point [x, y]")
        return [p.number() for p in items]


def json_type(v: Any) -> str:
    if v is None:
        return "null"
    return {bool: "a boolean", str: "a string", list: "a list", dict: "an object"}.get(type(v), repr(v))


def check_format(doc: Any, file: Path | None, family: str) -> None:
    """Accept ``family/1`` or ``family/1.x``; reject other major versions."""
    fmt = JsonDoc(file, doc)["format"].str()
    name, _, version = fmt.partition("/")
    if name != family:
        raise InputError(file, "format", f"expected '{family}/1', found '{fmt}'")
    if version.split(".")[0] != "1":
        raise InputError(file, "format", f"unsupported version '{fmt}' (this Popup reads {family}/1)")


def image_size(d: JsonDoc) -> tuple[int, int]:
    """``[width, height]`` [px], both positive integers."""
    size = d.items()
    if len(size) != 2:
        raise d.fail("expected [width, height]")
    w, h = size[0].integer(), size[1].integer()
    if w <= 0 or h <= 0:
        raise d.fail("expected positive width and height")
    return w, h
