"""Access control for fleets across machines: certificates (``certs``), the router's policy
and the router and robot Zenoh configuration files."""
