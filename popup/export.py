"""Export and replay dispatch: a scene file to one folder per simulator, and a replay of one of them.

Exporters are found through the ``popup.exporters`` entry-point group (see
``pyproject.toml``); ``popup`` never imports one by name.  Each export
folder gets a ``popup_export.json`` marker naming its exporter, so
:func:`replay_export` knows which simulator to run.
"""

from __future__ import annotations

import shutil
from importlib import import_module
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType
from typing import Any

from .errors import InputError
from .files import output_folder, read_json, write_json
from .scene import load_scene

MARKER = "popup_export.json"


def exporter_names() -> list[str]:
    """Names of the installed exporters, sorted."""
    return sorted(ep.name for ep in entry_points(group="popup.exporters"))


def exporter(name: str) -> ModuleType:
    """The exporter module registered as ``name``."""
    found = [ep for ep in entry_points(group="popup.exporters") if ep.name == name]
    if not found:
        raise InputError(None, "--to", f"unknown exporter '{name}' (expected one of {', '.join(exporter_names())})")
    return import_module(found[0].value)


def export_scene(scene_path: str | Path, out: str | Path, names: list[str], force: bool = False,
                 usd_format: str = "usda") -> list[tuple[str, Path]]:
    """Write ``out/<name>/`` for each exporter and a copy of the scene as ``out/scene.json``.

    The whole of ``out`` is built under a temporary name and moved into
    place at the end, so a failure leaves nothing behind; an existing ``out``
    is refused unless ``force``.  Returns (exporter, main file) pairs.
    """
    scene_path = Path(scene_path)
    if not names:
        raise InputError(None, "--to", "expected at least one exporter name")
    if len(set(names)) != len(names):
        raise InputError(None, "--to", f"an exporter is named twice in '{','.join(names)}'")
    modules = {name: exporter(name) for name in names}
    scene = load_scene(scene_path)
    options: dict[str, Any] = {"usd": {"usd_format": usd_format}}
    written = []
    out = Path(out)
    with output_folder(out, force=force) as tmp:
        shutil.copyfile(scene_path, tmp / "scene.json")
        for name, module in modules.items():
            folder = tmp / name
            folder.mkdir()
            main = Path(module.export(scene, folder, **options.get(name, {})))
            write_json(folder / MARKER, {"exporter": name, "main": main.name, "scene": "../scene.json"})
            written.append((name, out / name / main.relative_to(folder)))
    return written


def replay_export(folder: str | Path, mode: str | None = None) -> list[str]:
    """Run the simulator of one export folder (``out/export/sumo``) and return its summary lines."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "", "export folder not found")
    marker = folder / MARKER
    name = read_json(marker)["exporter"] if marker.exists() else folder.name
    module = exporter(name) if name in exporter_names() else None
    if module is None:
        raise InputError(folder, MARKER, "not an export folder (no popup_export.json and no exporter of that name)")
    if not hasattr(module, "replay"):
        raise InputError(folder, "", f"the {name} export has no replay")
    options = {} if mode is None else {"mode": mode}
    return list(module.replay(folder, **options))
