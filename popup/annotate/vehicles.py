"""A small knowledge base of vehicle sizes: common makes and models, and generic classes.

``popup job create --target car-1=toyota-corolla-2019`` looks the name up
here; ``--target car-1=3.9x1.6x1.5`` gives length x width x height in metres
instead.  Each entry notes where its numbers come from.  Model figures are the
manufacturer's published exterior dimensions for the base body style of that
model year (width without mirrors); they vary by a few centimetres between
trims and markets, which is well inside what dimension lines can resolve.
Generic classes are typical sizes for the class, for when the model is not
known.
"""

from __future__ import annotations

import difflib
import re
from typing import NamedTuple

import numpy as np

from ..errors import InputError
from ..geometry import Dimensions


class Vehicle(NamedTuple):
    key: str
    label: str
    dimensions: Dimensions  # length, width, height [m]
    source: str


_MAKER = "manufacturer specification sheet"

VEHICLES: dict[str, Vehicle] = {v.key: v for v in [
    # --- makes and models -------------------------------------------------------------
    Vehicle("toyota-corolla-2019", "Toyota Corolla sedan (2019-)", Dimensions(4.630, 1.780, 1.435),
            f"{_MAKER}, Toyota Corolla sedan E210, model years 2019-2022"),
    Vehicle("toyota-corolla-hatchback-2019", "Toyota Corolla hatchback (2019-)", Dimensions(4.370, 1.790, 1.435),
            f"{_MAKER}, Toyota Corolla hatchback E210"),
    Vehicle("toyota-camry-2018", "Toyota Camry (2018-)", Dimensions(4.880, 1.840, 1.445),
            f"{_MAKER}, Toyota Camry XV70"),
    Vehicle("toyota-prius-2016", "Toyota Prius (2016-2022)", Dimensions(4.540, 1.760, 1.470),
            f"{_MAKER}, Toyota Prius XW50"),
    Vehicle("toyota-rav4-2019", "Toyota RAV4 (2019-)", Dimensions(4.600, 1.855, 1.685),
            f"{_MAKER}, Toyota RAV4 XA50"),
    Vehicle("honda-civic-2016", "Honda Civic sedan (2016-2021)", Dimensions(4.630, 1.800, 1.415),
            f"{_MAKER}, Honda Civic sedan, 10th generation"),
    Vehicle("honda-accord-2018", "Honda Accord (2018-2022)", Dimensions(4.882, 1.862, 1.450),
            f"{_MAKER}, Honda Accord, 10th generation"),
    Vehicle("honda-cr-v-2017", "Honda CR-V (2017-2022)", Dimensions(4.586, 1.855, 1.689),
            f"{_MAKER}, Honda CR-V, 5th generation"),
    Vehicle("nissan-altima-2019", "Nissan Altima (2019-)", Dimensions(4.901, 1.850, 1.445),
            f"{_MAKER}, Nissan Altima L34"),
    Vehicle("hyundai-elantra-2017", "Hyundai Elantra (2017-2020)", Dimensions(4.570, 1.800, 1.450),
            f"{_MAKER}, Hyundai Elantra AD"),
    Vehicle("chevrolet-malibu-2016", "Chevrolet Malibu (2016-)", Dimensions(4.923, 1.854, 1.466),
            f"{_MAKER}, Chevrolet Malibu, 9th generation"),
    Vehicle("chevrolet-silverado-2019", "Chevrolet Silverado 1500 crew cab, short box (2019-)",
            Dimensions(5.886, 2.063, 1.917), f"{_MAKER}, Chevrolet Silverado 1500 T1XX crew cab 5'8\" box"),
    Vehicle("ford-f-150-2015", "Ford F-150 SuperCrew, 5.5 ft box (2015-2020)", Dimensions(5.890, 2.029, 1.961),
            f"{_MAKER}, Ford F-150 P552 SuperCrew 145\" wheelbase"),
    Vehicle("ford-focus-2012", "Ford Focus hatchback (2011-2018)", Dimensions(4.358, 1.823, 1.484),
            f"{_MAKER}, Ford Focus Mk3 5-door"),
    Vehicle("volkswagen-golf-2013", "Volkswagen Golf (Mk7, 2013-2020)", Dimensions(4.255, 1.799, 1.452),
            f"{_MAKER}, Volkswagen Golf Mk7 5-door"),
    Vehicle("volkswagen-passat-2005", "Volkswagen Passat sedan (B6, 2005-2010)", Dimensions(4.765, 1.820, 1.472),
            f"{_MAKER}, Volkswagen Passat B6 saloon"),
    Vehicle("bmw-3-series-2012", "BMW 3 Series sedan (F30, 2012-2019)", Dimensions(4.624, 1.811, 1.429),
            f"{_MAKER}, BMW 3 Series F30 saloon"),
    Vehicle("mercedes-c-class-2014", "Mercedes-Benz C-Class sedan (W205, 2014-2021)", Dimensions(4.686, 1.810, 1.442),
            f"{_MAKER}, Mercedes-Benz W205 saloon"),
    Vehicle("tesla-model-3-2017", "Tesla Model 3 (2017-2023)", Dimensions(4.694, 1.849, 1.443),
            f"{_MAKER}, Tesla Model 3"),
    Vehicle("tesla-model-y-2020", "Tesla Model Y (2020-)", Dimensions(4.751, 1.921, 1.624),
            f"{_MAKER}, Tesla Model Y"),
    # --- generic classes -----------------------------------------------------------------
    Vehicle("car", "car (unknown model)", Dimensions(3.88, 1.63, 1.53),
            "mean size of the 'Car' class in the KITTI object training labels (Geiger et al. 2012)"),
    Vehicle("van", "full-size van", Dimensions(5.93, 2.03, 2.50),
            "typical of the class: long-wheelbase panel vans (Ford Transit / Mercedes Sprinter class), rounded"),
    Vehicle("bus", "city bus (12 m)", Dimensions(12.00, 2.55, 3.00),
            "standard 12 m single-deck city bus at the EU maximum width of 2.55 m (Directive 96/53/EC)"),
    Vehicle("truck", "tractor with semi-trailer", Dimensions(16.50, 2.55, 4.00),
            "EU maximum length, width and height for an articulated vehicle (Directive 96/53/EC)"),
    Vehicle("motorcycle", "motorcycle", Dimensions(2.10, 0.80, 1.20),
            "typical of mid-size road motorcycles, rounded"),
]}

# Generic classes measured on the models above: the median of each dimension, to the centimetre.
_CLASSES = {
    "compact-car": ("compact car / hatchback", ("volkswagen-golf-2013", "ford-focus-2012",
                                                "toyota-corolla-hatchback-2019")),
    "sedan": ("mid-size sedan", ("toyota-camry-2018", "honda-accord-2018", "nissan-altima-2019",
                                 "chevrolet-malibu-2016")),
    "suv": ("compact SUV / crossover", ("toyota-rav4-2019", "honda-cr-v-2017")),
    "pickup": ("full-size pickup truck", ("ford-f-150-2015", "chevrolet-silverado-2019")),
}
for _key, (_label, _models) in _CLASSES.items():
    _dims = np.round(np.median([VEHICLES[m].dimensions for m in _models], axis=0), 2)
    VEHICLES[_key] = Vehicle(_key, _label, Dimensions(*map(float, _dims)),
                             "typical of the class: median of " + ", ".join(VEHICLES[m].label for m in _models))

_LWH = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*[xX*]\s*([0-9]*\.?[0-9]+)\s*[xX*]\s*([0-9]*\.?[0-9]+)\s*$")


def lookup(name: str) -> Vehicle:
    """A vehicle by key, by a unique key prefix (``toyota-corolla``), or ``LxWxH`` in metres."""
    m = _LWH.match(name)
    if m:
        dims = Dimensions(*(float(g) for g in m.groups()))
        if not all(0.3 <= d <= 30 for d in dims):
            raise InputError(None, "--target", f"dimensions {name} are not a plausible vehicle (0.3-30 m each)")
        return Vehicle(name, "vehicle of the given size", dims,
                       "given by the requester (length x width x height, metres)")
    key = name.strip().lower().replace(" ", "-").replace("_", "-")
    if key in VEHICLES:
        return VEHICLES[key]
    starts = [k for k in VEHICLES if k.startswith(key + "-")]
    if len(starts) > 1:  # "toyota-corolla": the model itself, not the hatchback
        years = [k for k in starts if re.fullmatch(r"\d{4}", k[len(key) + 1:])]
        starts = years if len(years) == 1 else starts
    if len(starts) == 1:
        return VEHICLES[starts[0]]
    hint = starts or difflib.get_close_matches(key, VEHICLES, n=3, cutoff=0.5)
    more = f" (did you mean {', '.join(hint)}?)" if hint else " (see 'popup job vehicles', or give LxWxH in metres)"
    raise InputError(None, "--target", f"unknown vehicle '{name}'{more}")


class TargetSpec(NamedTuple):
    """A ``--target``: its id, vehicle, and optionally the requester's box on one source frame."""

    id: str
    vehicle: Vehicle
    frame: int | None = None
    box: tuple[float, float, float, float] | None = None


def parse_target_spec(spec: str) -> TargetSpec:
    """``car-1=toyota-corolla-2019`` or ``car-1=3.9x1.6x1.5``, optionally ``@FRAME:x0,y0,x1,y1`` [px].

    FRAME is the source frame number (a KITTI file's number, a video's frame
    count from 0) on which the box is drawn.
    """
    what, at, where = spec.partition("@")
    tid, vehicle = parse_target(what)
    if not at:
        return TargetSpec(tid, vehicle)
    m = re.fullmatch(r"\s*(\d+)\s*:\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*",
                     where)
    if not m:
        raise InputError(None, "--target", f"expected ID=MODEL@FRAME:x0,y0,x1,y1 (e.g. car-1=car@0:412,170,520,240), "
                                           f"found '{spec}'")
    try:
        box = tuple(float(g) for g in m.groups()[1:])
    except ValueError:
        raise InputError(None, "--target", f"'{where}': box corners must be numbers") from None
    return TargetSpec(tid, vehicle, int(m.group(1)), box)  # type: ignore[arg-type]


def parse_target(spec: str) -> tuple[str, Vehicle]:
    """``car-1=toyota-corolla-2019`` or ``car-1=3.9x1.6x1.5`` to ``(target id, vehicle)``."""
    tid, sep, what = spec.partition("=")
    tid = tid.strip()
    if not sep or not tid or not what.strip():
        raise InputError(None, "--target", f"expected ID=MODEL or ID=LxWxH (e.g. car-1=toyota-corolla-2019), "
                                           f"found '{spec}'")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", tid):
        raise InputError(None, "--target", f"target id '{tid}' must be letters, digits, '-', '_' or '.'")
    return tid, lookup(what)
