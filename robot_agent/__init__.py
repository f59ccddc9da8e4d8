"""One robot. Pure cores, importing no zenoh: ``brain`` (:class:`RobotBrain`, one tick of
planning and control), ``planner`` (global path on M(k)), ``traffic`` (the traffic rule),
``local_planner`` and ``controller`` (RGB-RHC), ``lidar`` (scan to rays), ``design`` (the
offline controller design and its safety check). The adapter: ``node``
(:class:`~robot_agent.node.RobotProcess` with its map replica, :class:`Replica`), the only
module here that talks to Zenoh. Imports neither map_server nor simworld."""
