"""sim-town: a procedural district ray-cast with an HDL-32E model and written as ROS 2 bags.

Modules, in the order data flows through them:

- :mod:`~biloc_core.sim.materials`: surface materials (reflectivity, dropouts, foliage pass-through) -> intensity.
- :mod:`~biloc_core.sim.meshes`: primitive shapes accumulated into one triangle soup with per-triangle material ids.
- :mod:`~biloc_core.sim.roads`: the road network (curved streets, T-junctions, a roundabout) and the ground's
  material raster (asphalt, markings, crossings, sidewalks, grass, parking lot).
- :mod:`~biloc_core.sim.world`: the district (buildings, kerbs, poles, signs, trees, fences, parked-car slots,
  construction sites) from a world seed, and the per-drive scene (:func:`build_scene`) with the drive's changes.
- :mod:`~biloc_core.sim.raycast`: Embree ray casting (through embreex) and moving oriented boxes.
- :mod:`~biloc_core.sim.sensor`: the HDL-32E model (firing schedule, motion during the sweep, noise, dropouts).
- :mod:`~biloc_core.sim.drives`: routes, speed profiles, trajectories, moving vehicles, changes between drives.
- :mod:`~biloc_core.sim.presets`: the ``tiny`` / ``small`` / ``standard`` registry.
- :mod:`~biloc_core.sim.generate`: the whole pipeline, writing one bag per drive and ``splits.yaml``.
- :mod:`~biloc_core.sim.stats`: range-image channel statistics computed as DiffLoc's.
- :mod:`~biloc_core.sim.preview`: bird's-eye map and range-image PNGs.
"""

from __future__ import annotations
