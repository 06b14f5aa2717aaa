"""Benchmarks (``cav-bench``): the in-process environment against raw libsumo, the ROS stack
against a raw rclpy echo (:mod:`bench.echo`), and the trainer's update and collection rates. Each
prints ratios against a baseline measured in the same run; nothing imports this package.
"""
