"""The runtime every process shares: Zenoh session configuration (``transport``), the node
(inbox, counted publishing, liveliness, stats: ``node``), a process's table from key to
handler (``routes``), ROS 2 sessions (``rmw_zenoh``) and loopback helpers for tests and local
fleets (``loopback``). This is the only place below the processes that imports zenoh."""
