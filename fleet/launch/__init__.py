"""Starting fleets: resolving options and scenarios, ``up`` (the whole fleet on this machine),
the ``forkserver`` that forks its processes, and ``montecarlo`` (many runs)."""
