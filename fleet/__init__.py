"""Shared vocabulary of the RGB-RHC fleet: configuration, scenarios, maps, the grid graph
M(k), wire messages and the unicycle model. Nothing in this package opens a Zenoh session."""

__version__ = "0.1.0"
