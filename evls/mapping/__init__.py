"""Sonar mapping: beams into the world, the voxel map, the debris report.

* :mod:`~evls.mapping.beams` — ping times, echo detection, the mount, world points;
* :mod:`~evls.mapping.voxels` — the bounded sparse voxel map (mean of hits, speckle filter);
* :mod:`~evls.mapping.mapper` — :class:`~evls.mapping.mapper.SonarMapper`, what the pipeline
  drives (socket bytes in, ``cloud.ply`` / ``debris.json`` / ``debris.png`` out);
* :mod:`~evls.mapping.ply` — the ``cloud.ply`` writer and reader;
* :mod:`~evls.mapping.debris` — floor level, heightmap, objects on the floor, the report;
* :mod:`~evls.mapping.scene_distance` — exact point–surface distances to a simulated tank;
* :mod:`~evls.mapping.truth` — mapping a simulated dive with its true poses (tests, benchmarks).
"""
