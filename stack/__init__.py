"""The whole stack as separate OS processes: ``cav-launch`` and its lifecycle manager.

It stands on the road side and the vehicles (the scenario, to know the spec every CAV must
share; the policies, to check a checkpoint before anything starts; the report code, for the
table and the PNG). Only :mod:`experiments` imports it, for the one set-up of a run that the
launcher and the in-process tools share (:mod:`stack.run_setup`, which loads no ROS); the
vehicle side (:mod:`cav_nodes`) and the trainer need none of it.
"""
