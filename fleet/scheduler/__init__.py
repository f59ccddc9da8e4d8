"""The scheduler: its task rule as a pure core (``rule``: no zenoh, no files) and the process
that wires it to Zenoh (``node``)."""
