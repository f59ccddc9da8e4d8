"""The simulated floor. Pure cores, importing no zenoh: ``physics`` (the pymunk
:class:`World`: robots stepped on ``fleet.unicycle``, walls, boxes, disks, contacts),
``disturbance`` (the bounded disturbances, drawn by ``fleet.unicycle``), ``raycast`` (the
LiDAR), ``actors`` (walkers and moving obstacles). The adapter: ``node``
(:class:`~simworld.node.WorldProcess`: publishes states, scans and the clock, applies the
commands behind the onboard watchdog, gates lockstep, answers ``world/map_version``).
Imports neither map_server nor robot_agent."""
