"""Shared vocabulary of the RGB-RHC fleet: configuration, scenarios, maps, the grid graph
M(k) and the one ray merge (``merge``), wire messages with the one key table (``messages``)
and the unicycle model; pure, importing no zenoh and no typer. The subpackages hold the
runtime (``runtime``), the scheduler, the log tools (``logs``), launching (``launch``), access
control (``access``) and the command line (``cli``)."""

__version__ = "0.1.0"
