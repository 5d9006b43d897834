"""Thin rclpy adapters over t3dp_core: every message codec in :mod:`t3dp_nodes.codecs`, one node module per node."""
