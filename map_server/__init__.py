"""The map server process: ``node`` holds the one grid matrix M(k) as
:class:`~map_server.node.MapServerProcess` (merges every robot's ray batches with
:class:`fleet.merge.MapMerger`, publishes ``map/delta``, answers ``map/snapshot``, persists its
state and continues the fleet's map versions after a restart). The merge itself is pure and
lives in the vocabulary (``fleet/merge.py``), so a robot can run it too; this package imports
neither robot_agent nor simworld."""
