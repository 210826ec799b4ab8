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


def write_json(path: str | Path, document: Any) -> None:
    """Write ``document`` as JSON atomically (temporary name, then rename)."""
    path = Path(path)
    text = json.dumps(document, indent=1, allow_nan=False) + "\n"
    write_text(path, text)


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` atomically (temporary name in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_json(path: str | Path) -> Any:
    """Parse a JSON file; a missing, empty or malformed file is an :class:`InputError`."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(path, "", "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, "", f"cannot read: {exc}") from None
    if not text.strip():
        raise InputError(path, "", "file is empty, expected a JSON document")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, "", f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None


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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_UMASK)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
