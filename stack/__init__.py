"""The whole stack as separate OS processes: ``cav-launch`` and its lifecycle manager.

It stands on every other package (the scenario, to know the spec every CAV must share; the
policies, to check a checkpoint before anything starts; the report code, for the table and the
PNG); nothing imports it. The vehicle side (:mod:`cav_nodes`) needs none of it.
"""
