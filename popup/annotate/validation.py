"""What a worker may send: strict JSON bodies, pydantic models, and the checks against the image.

Request bodies are limited in size, parsed as strict JSON (no NaN), validated
by pydantic models and then checked against the image (every point and the
crop inside it, no zero-length line, each entry either drawn or skipped).
:func:`check_submission` returns the body to store, rounded the way it is
stored, and checks the rounded values (a crop that only rounding makes empty
is refused here, not found later by the export).
"""

from __future__ import annotations

import json
import math
import re
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from starlette.requests import Request

from ..geometry import ENTRIES

MAX_BODY = 64 * 1024
MAX_DEPTH = 16
"""Deepest nesting of arrays and objects a body may have (a submission needs 4)."""
MAX_NUMBER_CHARS = 40
"""Longest number literal a body may hold (a coordinate needs about 20)."""
MAX_LINES_PER_ENTRY = 8
MAX_REASON = 500
NOT_VISIBLE = "not visible"
"""The skip reason of every entry of a "not visible in this frame" submission (it has no crop)."""

Number = Annotated[float, Field(allow_inf_nan=False)]


class ClientError(Exception):
    """A request the server refuses: HTTP ``status`` and a message for the person."""

    def __init__(self, status: int, message: str):
        self.status, self.message = status, message


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class LineIn(_Strict):
    entry: Literal["length", "width", "height"]
    points: list[list[Number]] | None = None
    closer_end: Literal[0, 1] | None = None
    front_end: Literal[0, 1] | None = None
    skipped: bool = False
    reason: Literal["occluded", "instructions", "other"] | None = None
    text: Annotated[str, Field(max_length=MAX_REASON)] | None = None
    seconds: Annotated[float, Field(ge=0, le=86400, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _shape(self) -> LineIn:
        if self.skipped:
            if self.points is not None:
                raise ValueError("a skipped entry has no points")
            if self.reason is None:
                raise ValueError("a skipped entry needs a reason (occluded, instructions or other)")
            if self.reason == "other" and not (self.text or "").strip():
                raise ValueError("reason 'other' needs a text")
        else:
            if self.points is None or len(self.points) != 2 or any(len(p) != 2 for p in self.points):
                raise ValueError("a line needs points [[x0, y0], [x1, y1]]")
        if self.front_end is not None and self.entry != "length":
            raise ValueError("front_end belongs to length lines only")
        return self


class SubmissionIn(_Strict):
    """A worker's answer for one frame and target: a crop and lines, or ``not_visible``."""

    id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{8,64}$")]
    frame: Annotated[str, Field(pattern=r"^[0-9a-f]{1,32}$")]
    target: Annotated[str, Field(min_length=1, max_length=64)]
    crop: Annotated[list[Number], Field(min_length=4, max_length=4)] | None = None
    lines: Annotated[list[LineIn], Field(max_length=3 * MAX_LINES_PER_ENTRY)] = []
    not_visible: bool = False
    seconds: Annotated[float, Field(ge=0, le=86400, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _shape(self) -> SubmissionIn:
        if self.not_visible:
            if self.crop is not None or self.lines:
                raise ValueError("a 'not visible' answer has no crop and no lines")
        elif self.crop is None or not self.lines:
            raise ValueError("expected a crop and lines (or not_visible: true)")
        return self


def _reject_constant(name: str) -> Any:
    raise ClientError(400, f"malformed JSON: {name} is not a number JSON allows")


async def json_body(request: Request) -> Any:
    """The request's JSON body, at most :data:`MAX_BODY` bytes, without NaN or Infinity."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            if int(declared) > MAX_BODY:
                raise ClientError(413, f"request body larger than {MAX_BODY} bytes")
        except ValueError:
            raise ClientError(400, "bad Content-Length") from None
    if request.headers.get("content-type", "").split(";")[0].strip().lower() != "application/json":
        raise ClientError(415, "expected Content-Type: application/json")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > MAX_BODY:
            raise ClientError(413, f"request body larger than {MAX_BODY} bytes")
        chunks.append(chunk)
    raw = b"".join(chunks)
    depth = nesting_depth(raw)
    if depth > MAX_DEPTH:
        raise ClientError(400, f"malformed JSON: nested {depth} deep, at most {MAX_DEPTH} allowed")
    try:
        return json.loads(raw.decode("utf-8"), parse_constant=_reject_constant, parse_int=_int, parse_float=_float)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ClientError(400, f"malformed JSON: {exc}") from None


_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')


def nesting_depth(raw: bytes) -> int:
    """How deep arrays and objects nest in JSON text ``raw`` (brackets inside strings do not count)."""
    bare = np.frombuffer(_STRING.sub(b'""', raw), np.uint8)
    step = np.isin(bare, (ord("["), ord("{"))).astype(np.int32) - np.isin(bare, (ord("]"), ord("}")))
    return int(np.cumsum(step).max(initial=0))


def _int(text: str) -> int:
    if len(text) > MAX_NUMBER_CHARS:
        raise ClientError(400, f"malformed JSON: a number of {len(text)} digits, at most {MAX_NUMBER_CHARS} allowed")
    return int(text)


def _float(text: str) -> float:
    value = float(text) if len(text) <= MAX_NUMBER_CHARS else math.inf
    if not math.isfinite(value):
        raise ClientError(400, f"malformed JSON: {text[:20]}{'...' * (len(text) > 20)} is not a finite number "
                               f"of at most {MAX_NUMBER_CHARS} characters")
    return value


def parse_submission(data: Any) -> SubmissionIn:
    try:
        return SubmissionIn.model_validate(data)
    except ValidationError as exc:
        parts = []
        for err in exc.errors()[:3]:
            loc = ".".join(str(x) for x in err["loc"])
            parts.append(f"{loc}: {err['msg']}" if loc else err["msg"])
        raise ClientError(422, "invalid submission: " + "; ".join(parts)) from None


def _r(v: float) -> float:
    return round(v, 3)


def _entry_lines(e: str, group: list[LineIn], width: int, height: int) -> list[dict[str, Any]]:
    skipped = [ln for ln in group if ln.skipped]
    if skipped and len(group) > 1:
        raise ClientError(422, f"{e}: an entry is either drawn or skipped, not both")
    if len(group) > MAX_LINES_PER_ENTRY:
        raise ClientError(422, f"{e}: at most {MAX_LINES_PER_ENTRY} lines per entry")
    out: list[dict[str, Any]] = []
    if skipped:
        ln = skipped[0]
        reason = ln.reason if ln.reason != "other" else (ln.text or "").strip()
        item: dict[str, Any] = {"entry": e, "skipped": True, "reason": reason}
        if ln.seconds is not None:
            item["seconds"] = _r(ln.seconds)
        return [item]
    for ln in group:
        assert ln.points is not None
        (ax, ay), (bx, by) = ((_r(x), _r(y)) for x, y in ln.points)
        for x, y in ((ax, ay), (bx, by)):
            if not (0 <= x <= width and 0 <= y <= height):
                raise ClientError(422, f"{e}: endpoint ({x:g}, {y:g}) outside the {width}x{height} image")
        if math.hypot(bx - ax, by - ay) < 1.0:
            raise ClientError(422, f"{e}: a line shorter than one pixel")
        item = {"entry": e, "points": [[ax, ay], [bx, by]], "closer_end": ln.closer_end}
        if ln.front_end is not None:
            item["front_end"] = ln.front_end
        if ln.seconds is not None:
            item["seconds"] = _r(ln.seconds)
        out.append(item)
    return out


def check_submission(sub: SubmissionIn, width: int, height: int) -> dict[str, Any]:
    """Check a validated submission against a ``width`` x ``height`` image; return the body to store.

    The body is ``{"crop", "lines"}`` in ``popup.annotations/1`` terms
    (``front_end`` on length lines).  "Not visible" is stored with
    ``not_visible: true``, no crop and every entry skipped with reason
    :data:`NOT_VISIBLE` (so the status counts it); the export writes it as the
    format's ``visible: false`` without lines.
    """
    if sub.not_visible:
        sec = None if sub.seconds is None else _r(sub.seconds)
        return {"crop": None, "not_visible": True,
                "lines": [{"entry": e, "skipped": True, "reason": NOT_VISIBLE, **({"seconds": sec} if sec else {})}
                          for e in ENTRIES]}
    assert sub.crop is not None
    x0, y0, x1, y1 = crop = [_r(v) for v in sub.crop]
    if not (x0 < x1 and y0 < y1):
        raise ClientError(422, "crop: expected x0 < x1 and y0 < y1 (after rounding to 0.001 px)")
    if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
        raise ClientError(422, f"crop: box outside the {width}x{height} image")
    by_entry: dict[str, list[LineIn]] = {e: [] for e in ENTRIES}
    for ln in sub.lines:
        by_entry[ln.entry].append(ln)
    lines: list[dict[str, Any]] = []
    for e in ENTRIES:
        if not by_entry[e]:
            raise ClientError(422, f"{e}: draw at least one line or press 'I cannot draw'")
        lines += _entry_lines(e, by_entry[e], width, height)
    return {"crop": crop, "lines": lines}
