"""What trains: the learning algorithms (QMIX and its variants, VDN, IQL, PPO: learners, mixers,
targets, replay, the fused recurrence) and the run loops (``cav-train`` from the in-process
scenario or from recorded bags, the collectors, rollouts, and the collect-and-train round
``cav-round``). It imports the agent network from :mod:`cav_nodes`, never a copy of it, and bag
decoding from :mod:`bags`.
"""
