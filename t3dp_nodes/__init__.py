"""Thin rclpy adapters over t3dp_core: message conversions here, one node module per node."""
