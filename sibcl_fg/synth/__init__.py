"""The synthetic world: procedural towns, drives, sensors, and the writers of the layouts the
loaders read (KITTI raw, KITTI-CVL, XYZ tiles, SIBCL grid tiles, Ford Multi-AV).

Towns: ``town`` (``generate_town``, the assembly) runs ``streets``, ``roads``, ``blocks``,
``buildings``, ``ground``, ``terrain``, ``vegetation``, ``furniture`` and ``cars`` (helpers:
``styles``, ``geom2d``, ``raster``); ``tiny`` is a hand-made test town; ``world`` the data model.
Drives: ``drives`` (``generate_drives``) with ``routes`` and ``trajectory``.
Sensors: ``scene`` (the embree ray caster over ``meshes``), ``materials``, ``camera_sim``,
``lidar_sim``, ``oxts_sim``, ``satellite_sim``.
Layouts: ``export`` (``synthesize``, the ``sibcl-fg synth`` pipeline) with ``town_export``,
``world_doc`` and ``kitti_files``; ``sibcl_layout``; ``ford_layout`` with ``ford_format``.
"""
