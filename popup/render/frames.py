"""Finding what a picture is drawn on: the annotations behind tracks, and the source frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..annotations import Annotations
from ..errors import InputError
from ..files import read_json
from ..tracks import Tracks
from .style import CANVAS_GREY


def find_annotations(tracks_path: Path, tracks: Tracks, source: dict[str, Any] | None = None) -> Path | None:
    """The annotations behind a tracks file: ``annotations.json`` beside it, else the file named by the
    tracks' ``params.annotations``, else by a scene's ``source.annotations`` (``source`` or the
    ``scene.json`` beside the tracks); relative names resolve from the working folder, then the tracks' folder.
    """
    folder = Path(tracks_path).parent
    if (folder / "annotations.json").exists():
        return folder / "annotations.json"
    if source is None and (folder / "scene.json").exists():
        doc = read_json(folder / "scene.json")
        source = doc.get("source") if isinstance(doc, dict) else None
    for named in (tracks.params.get("annotations"), (source or {}).get("annotations")):
        found = resolve_path(named, [folder]) if isinstance(named, str) else None
        if found is not None:
            return found
    return None


def resolve_path(name: str, folders: list[Path]) -> Path | None:
    """``name`` as given (absolute or from the working folder), else relative to each of ``folders``."""
    for cand in [Path(name)] + [f / name for f in folders]:
        if cand.exists():
            return cand
    return None


def frame_image(ann: Annotations, index: int) -> Path | None:
    """The image of video frame ``index``: the annotated frame's, else the sibling named like them.

    Annotated frames named by zero-padded index (``frames/000005.png``) give
    the pattern for frames between them; None when there is no such file.
    """
    by_index = ann.frame_by_index()
    if index in by_index and by_index[index].image is not None:
        return by_index[index].image
    for fr in ann.video.frames:
        if fr.image is not None and fr.image.stem.isdigit() and int(fr.image.stem) == fr.index:
            cand = fr.image.with_name(f"{index:0{len(fr.image.stem)}d}{fr.image.suffix}")
            return cand if cand.exists() else None
    return None


def read_frame(path: Path | None, size: tuple[int, int]) -> NDArray[np.uint8]:
    """The BGR image at ``path``, or a grey canvas of ``size`` (W, H) when there is none."""
    if path is not None:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(path, "", "cannot read the frame image")
        if (img.shape[1], img.shape[0]) != tuple(size):
            raise InputError(path, "", f"image is {img.shape[1]}x{img.shape[0]} px, the annotations say "
                             f"video.image_size {size[0]}x{size[1]}")
        return np.asarray(img, dtype=np.uint8)
    return np.full((size[1], size[0], 3), CANVAS_GREY, np.uint8)
