"""Bag I/O above the recorder: decoding recorded rosbag2 bags into training episodes
(:mod:`bags.decode`) and the ``cav-bag`` tool (info, recover, render). It stands on
:mod:`sim_bridge` (the bag reader and the scenario), :mod:`cav_core` and :mod:`viz`.
"""
