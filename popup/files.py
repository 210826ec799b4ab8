"""Writing outputs so that a failure never leaves a half-written file behind."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .errors import InputError

_UMASK = os.umask(0)
os.umask(_UMASK)

MAX_INPUT_BYTES = 512 * 1024**2
"""Largest JSON input read [bytes]."""
MAX_DIGITS = 40
"""Most digits an integer in a JSON input may have."""


def _where(path: Path, exc: OSError) -> InputError:
    return InputError(path, "", f"cannot write: {exc.strerror or exc}")


def write_json(path: str | Path, document: Any) -> None:
    """Write ``document`` as JSON atomically (temporary name, then rename)."""
    path = Path(path)
    text = json.dumps(document, indent=1, allow_nan=False) + "\n"
    write_text(path, text)


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` atomically (temporary name in the same folder, then rename)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "", "is a folder, expected a file to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise _where(path, exc) from None
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise _where(path, exc) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_json(path: str | Path) -> Any:
    """Parse a JSON file; a missing, empty or malformed file is an :class:`InputError`."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "", "file not found")
    if not path.is_file():
        raise InputError(path, "", "not a regular file (a folder, pipe or device), expected a JSON file")
    if path.stat().st_size > MAX_INPUT_BYTES:
        raise InputError(path, "", f"larger than {MAX_INPUT_BYTES // 1024**2} MiB, expected a Popup JSON file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, "", f"cannot read: {exc}") from None
    if not text.strip():
        raise InputError(path, "", "file is empty, expected a JSON document")
    return parse_json_text(text, path)


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_DIGITS:
        raise ValueError(f"an integer of {len(text.lstrip('-'))} digits (at most {MAX_DIGITS})")
    return int(text)


def parse_json_text(text: str, path: Path | None = None) -> Any:
    """Parse JSON with Popup's limits (integers of at most :data:`MAX_DIGITS` digits, nesting the
    interpreter can hold); anything else is an :class:`InputError` naming ``path``."""
    try:
        return json.loads(text, parse_int=_bounded_int)
    except RecursionError:
        raise InputError(path, "", "JSON nested too deeply for a Popup document") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, "", f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except ValueError as exc:
        raise InputError(path, "", f"not a Popup JSON document: {exc}") from None


def read_marker(folder: str | Path, name: str, what: str) -> Any:
    """The JSON marker file ``name`` an exporter left in ``folder``; its absence means not a ``what`` export."""
    path = Path(folder) / name
    if not path.is_file():
        raise InputError(folder, name, f"not a {what} export folder (no {name})")
    return read_json(path)


@contextmanager
def output_folder(path: str | Path, force: bool = False) -> Iterator[Path]:
    """Build a whole output folder under a temporary name and move it into place.

    An existing ``path`` is refused unless ``force``; on any error nothing is
    left at ``path`` (and a forced, existing folder is kept as it was).
    """
    path = Path(path)
    if path.exists() and not force:
        raise InputError(path, "", "output folder exists (use --force to replace it)")
    if path.exists() and not path.is_dir():
        raise InputError(path, "", "exists and is not a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    except OSError as exc:
        raise _where(path, exc) from None
    os.chmod(tmp, 0o777 & ~_UMASK)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _where(path, exc) from None
