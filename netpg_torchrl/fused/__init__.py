"""The fused engine: NetPG on the newsvendor game for many runs at once, for throughput."""

from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec

__all__ = ["FusedNewsvendorNetPG", "FusedRunSpec"]
