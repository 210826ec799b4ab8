"""OpenDRIVE road files for the OpenSCENARIO and CARLA exports: the generated road or junction, with a header
that tells the truth.

scenariogeneration writes header revMinor 5 and an ``elevationProfile``
without an ``elevation``, which the 1.5 schema rejects.  The file written here
claims OpenDRIVE 1.7 (revMajor 1, revMinor 7), the schema scenariogeneration
ships and the tests validate against, and every profile holds its flat
polynomial (``a = b = c = d = 0``): the generated road is flat at z = 0.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from popup.files import write_text
from popup.scene import Scene
from popup.scene_builder.roads import Junction, junction

REV_MAJOR, REV_MINOR = 1, 7


def finish(root: ET.Element) -> ET.Element:
    """Set the header's revision to :data:`REV_MINOR` and fill empty elevation / superelevation profiles."""
    header = root.find("header")
    if header is not None:
        header.set("revMajor", str(REV_MAJOR))
        header.set("revMinor", str(REV_MINOR))
    for road in root.iter("road"):
        for profile, child in (("elevationProfile", "elevation"), ("lateralProfile", "superelevation")):
            el = road.find(profile)
            if el is not None and not len(el):
                ET.SubElement(el, child, s="0.0", a="0.0", b="0.0", c="0.0", d="0.0")
    return root


def _write(root: ET.Element, path: Path) -> Path:
    ET.indent(root)
    write_text(path, '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, "unicode") + "\n")
    return path


def write_road(scene: Scene, path: Path) -> Path:
    """The generated road of ``scene`` as OpenDRIVE 1.7: the junction its tracks imply
    (:func:`popup.scene_builder.roads.junction`), else its straight road."""
    crossing = junction(scene.actors)
    return write_generated_road(scene, path) if crossing is None else write_junction(crossing, path)


def write_junction(crossing: Junction, path: Path) -> Path:
    """Two crossing roads and their junction (SUMO's netconvert from the same nodes and edges as the SUMO
    export, so both networks agree), with the header and profiles of :func:`finish`."""
    import tempfile

    from .sumo import _write_xml, junction_xml, netconvert

    with tempfile.TemporaryDirectory() as tmp:
        nodes, edges = junction_xml(crossing)
        _write_xml(nodes, Path(tmp) / "j.nod.xml")
        _write_xml(edges, Path(tmp) / "j.edg.xml")
        netconvert(["--node-files", str(Path(tmp) / "j.nod.xml"), "--edge-files", str(Path(tmp) / "j.edg.xml"),
                    "--opendrive-output", str(Path(tmp) / "j.xodr")], "road")
        root = ET.parse(Path(tmp) / "j.xodr").getroot()
    return _write(finish(root), path)


def write_generated_road(scene: Scene, path: Path) -> Path:
    """The scene's generated straight road (centreline ends, lane counts, width) as OpenDRIVE 1.7."""
    from scenariogeneration import xodr

    road = scene.road
    start, end = road.centerline[0], road.centerline[-1]
    length = float(np.linalg.norm(end - start))
    odr_road = xodr.create_road(xodr.Line(length), id=0, left_lanes=road.lanes_left, right_lanes=road.lanes_right,
                                lane_width=road.lane_width)
    odr_road.planview.set_start_point(float(start[0]), float(start[1]),
                                      math.atan2(end[1] - start[1], end[0] - start[0]))
    odr = xodr.OpenDrive("popup_road")
    odr.add_road(odr_road)
    odr.adjust_roads_and_lanes()
    return _write(finish(odr.get_element()), path)
