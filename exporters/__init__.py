"""Simulator exporters: one module per simulator, each reading a :class:`popup.scene.Scene`.

Every module (``sumo``, ``mujoco``, ``usd``, ``openscenario``, ``highway``,
``kitti``) exposes ``export(scene, out, **opts) -> Path`` and
``read_back(out) -> dict[str, ActorPoses]`` (see :mod:`popup.scene`), imports
its simulator package only inside its functions, and states in its docstring
every convention it converts.  ``popup`` finds them through the
``popup.exporters`` entry-point group and never imports them by name.
"""
