"""Popup: 3D vehicle tracks from crowd-drawn dimension lines (Song et al., IUI 2019).

The flow, one module per stage::

    annotations.load_annotations -> filtering.filter_outliers -> reconstruct.reconstruct
    -> scene.build_scene -> (exporters/) ; overlay.draw_overlays

Conventions (frames, units, angle signs) live in :mod:`popup.geometry`.
"""

__version__ = "0.1.0"
