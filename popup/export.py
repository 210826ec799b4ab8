"""Stage 4: the exporter contract, discovery by capability, and export / replay dispatch.

An exporter is a module of ``popup_exporters`` (the repository's
``exporters/`` folder) with a module-level :class:`Exporter`, registered in the
``popup.exporters`` entry-point group (``pyproject.toml``).  ``popup`` never
imports one by name: it asks for the exporters that have a capability
(:func:`exporters_with`), or for the one a user named (:func:`exporter`).

Every exporter converts from :class:`popup.scene.Scene` (world frame of
:mod:`popup.geometry`) to its simulator's conventions at its edge and says so
in its module docstring.  Its heavy packages are imported inside its
functions; :func:`require` turns a missing one into a one-line error naming
the extra to install.  Each export folder gets a ``popup_export.json`` marker
naming its exporter, so :func:`replay_export` and :mod:`popup.verify` know
which module reads it back.

With ``samples`` (a scene holding joint posterior samples, ``popup scene
--samples``), :func:`export_scene` also writes one variant per sample, laid
out as the mean export is: ``out/variant-000/scene.json`` (that sample's
scene, :func:`popup.scene_builder.builder.variant`) and
``out/variant-000/<exporter>/``, so every tool that reads an export reads a
variant; an exporter with a ``variants`` hook (OpenSCENARIO: a
ParameterValueDistribution) also gets one file that enumerates them all.
"""

from __future__ import annotations

import importlib.util
import shutil
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .files import output_folder, read_json, write_json
from .scene import ActorPoses, CameraTrack, Collision, Scene, load_scene, save_scene

MARKER = "popup_export.json"
GROUP = "popup.exporters"


class ExportFn(Protocol):
    def __call__(self, scene: Scene, out: Path, **options: Any) -> Path:
        """Write the export into the existing, empty folder ``out``; return its main file."""


class ReadBackFn(Protocol):
    def __call__(self, out: Path) -> dict[str, ActorPoses]:
        """World poses per actor id, read back from the files (through the simulator where it runs one)."""


class ReplayFn(Protocol):
    def __call__(self, out: Path, **options: Any) -> list[str]:
        """Run the simulator on the export; summary lines to print."""


class RenderFramesFn(Protocol):
    def __call__(self, out: Path, frame_indices: NDArray) -> dict[int, NDArray[np.uint8]]:
        """RGB images ``(H, W, 3)`` through the exported source camera, by source-video frame index."""


class CollisionsFn(Protocol):
    def __call__(self, out: Path) -> dict[str, tuple[Collision, ...]]:
        """First contacts as the simulator reports them, by reporter name (after :attr:`Exporter.replay`)."""


class VariantsFn(Protocol):
    def __call__(self, out: Path, mean: Path, variants: list[Path], **options: Any) -> Path:
        """Write into the empty folder ``out`` one file that enumerates the variant exports ``variants``
        (its own folders, beside the mean export ``mean``); return it."""


class CameraReadBackFn(Protocol):
    def __call__(self, out: Path) -> CameraTrack:
        """The exported source camera at every scene time."""


@dataclass(frozen=True)
class Exporter:
    """One simulator's exporter: what it needs, what it does, and the optional capabilities it has."""

    name: str
    extra: str
    """The ``popup[...]`` extra that installs what it needs."""
    requires: tuple[str, ...]
    """Importable module names it needs (checked by :func:`require` before use)."""
    export: ExportFn
    read_back: ReadBackFn
    replay: ReplayFn | None = None
    render_frames: RenderFramesFn | None = None
    collisions: CollisionsFn | None = None
    camera_read_back: CameraReadBackFn | None = None
    variants: VariantsFn | None = None
    """Enumerate variant exports in one file a scenario runner sweeps (``out/<name>-variants/``)."""
    options: tuple[str, ...] = ()
    """Keyword options of :attr:`export` that :func:`export_scene` may pass."""
    title: str = ""
    """How the simulator is named for people (default: :attr:`name`)."""

    @property
    def label(self) -> str:
        return self.title or self.name


CAPABILITIES = ("replay", "render_frames", "collisions", "camera_read_back")


def _registered() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def exporter_names() -> list[str]:
    """Names of the installed exporters, sorted."""
    return sorted(_registered())


def exporter(name: str) -> Exporter:
    """The exporter registered as ``name``; its requirements are checked (:func:`require`)."""
    registered = _registered()
    if name not in registered:
        raise InputError(None, "--to", f"unknown exporter '{name}' (expected one of {', '.join(sorted(registered))})")
    found = registered[name].load()
    if not isinstance(found, Exporter) or found.name != name:
        raise TypeError(f"entry point {registered[name].value} is not the Exporter named {name!r}")
    return require(found)


def require(found: Exporter) -> Exporter:
    """``found`` if every module it needs imports; else a one-line error saying what to install."""
    missing = [m for m in found.requires if importlib.util.find_spec(m) is None]
    if missing:
        raise InputError(None, found.name, f"the {found.name} exporter needs {', '.join(missing)}: "
                                           f"pip install 'popup[{found.extra}]'")
    return found


def exporters_with(capability: str) -> list[Exporter]:
    """The installed exporters that have ``capability`` (one of :data:`CAPABILITIES`), sorted by name."""
    if capability not in CAPABILITIES:
        raise ValueError(f"unknown capability {capability!r}; expected one of {CAPABILITIES}")
    found = []
    for name in exporter_names():
        try:
            e = exporter(name)
        except InputError:  # its extra is not installed: it has no capability here
            continue
        if getattr(e, capability) is not None:
            found.append(e)
    return found


def export_scene(scene_path: str | Path, out: str | Path, names: list[str], force: bool = False,
                 usd_format: str = "usda", osc_version: str = "1.2", hero: str | None = None,
                 samples: int = 0) -> list[tuple[str, Path]]:
    """Write ``out/<name>/`` for each exporter and a copy of the scene as ``out/scene.json``; with
    ``samples``, also ``out/variant-XXX/`` (scene and exports) for the scene's first ``samples`` joint
    samples, and ``out/<name>-variants/`` for each exporter that enumerates them.

    The whole of ``out`` is built under a temporary name and moved into
    place at the end, so a failure leaves nothing behind; an existing ``out``
    is refused unless ``force``.  Returns (exporter, main file) pairs.
    """
    scene_path = Path(scene_path)
    if not names:
        raise InputError(None, "--to", "expected at least one exporter name")
    if len(set(names)) != len(names):
        raise InputError(None, "--to", f"an exporter is named twice in '{','.join(names)}'")
    chosen = {name: exporter(name) for name in names}
    scene = load_scene(scene_path)
    held = 0 if scene.samples is None else scene.samples.size
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 0 or samples > held:
        raise InputError(scene_path, "samples", f"--samples {samples}: the scene holds {held} joint samples "
                                                "(popup scene --samples N keeps them)")
    given: dict[str, Any] = {"usd_format": usd_format, "osc_version": osc_version,
                             **({"hero": hero} if hero is not None else {})}
    written = []
    out = Path(out)
    with output_folder(out, force=force) as tmp:
        shutil.copyfile(scene_path, tmp / "scene.json")
        if scene.road.source is not None and Path(scene.road.source).is_file():  # the copy reads it from beside it
            shutil.copyfile(scene.road.source, tmp / Path(scene.road.source).name)
        for name, e in chosen.items():
            main = _export_one(e, scene, tmp, given)
            written.append((name, out / name / main.relative_to(tmp / name)))
        if samples:
            from .scene_builder.builder import variant

            for k in range(samples):
                v = tmp / variant_name(k)
                v.mkdir()
                vscene = variant(scene, k)
                save_scene(vscene, v / "scene.json")
                if scene.road.source is not None and Path(scene.road.source).is_file():
                    shutil.copyfile(scene.road.source, v / Path(scene.road.source).name)
                for e in chosen.values():
                    _export_one(e, vscene, v, given)
            for name, e in chosen.items():
                if e.variants is not None:
                    folder = tmp / f"{name}-variants"
                    folder.mkdir()
                    main = Path(e.variants(folder, tmp / name, [tmp / variant_name(k) / name for k in range(samples)]))
                    written.append((f"{name}-variants", out / folder.name / main.relative_to(folder)))
    return written


def variant_name(k: int) -> str:
    """The folder of joint sample ``k``'s export: ``variant-000``."""
    return f"variant-{k:03d}"


def _export_one(e: Exporter, scene: Scene, root: Path, given: dict[str, Any]) -> Path:
    """``root/<e.name>/`` from ``scene`` (whose copy is ``root/scene.json``), with its marker; the main file."""
    folder = root / e.name
    folder.mkdir()
    main = Path(e.export(scene, folder, **{k: v for k, v in given.items() if k in e.options}))
    write_json(folder / MARKER, {"exporter": e.name, "main": main.name, "scene": "../scene.json"})
    return main


def folder_exporter(folder: Path) -> Exporter:
    """The exporter that wrote the export ``folder`` (its marker, else the folder's name)."""
    marker = folder / MARKER
    doc = read_json(marker) if marker.exists() else {"exporter": folder.name}
    name = doc.get("exporter") if isinstance(doc, dict) else None
    if name not in exporter_names():
        where = (marker, "exporter") if marker.exists() else (folder, "")
        raise InputError(*where, f"not an export folder of an installed exporter "
                                 f"(expected one of {', '.join(exporter_names())}, found {name!r})")
    return exporter(str(name))


def replay_export(folder: str | Path, mode: str | None = None) -> list[str]:
    """Run the simulator of one export folder (``out/export/sumo``) and return its summary lines."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "", "export folder not found")
    e = folder_exporter(folder)
    if e.replay is None:
        raise InputError(folder, "", f"the {e.name} export has no replay")
    return list(e.replay(folder, **({} if mode is None else {"mode": mode})))
