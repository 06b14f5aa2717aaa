"""Learning and evaluation side: QMIX (and VDN, IQL) learners, mixers, replay and targets, the
trainer (``cav-train``) from the in-process scenario or from recorded bags, the collect-and-train
round (``cav-round``), evaluation (``cav-eval``), bag decoding (``cav-bag``) and the benchmarks
(``cav-bench``). It stands on every other package and imports the agent network from
:mod:`cav_nodes`, never a copy of it.
"""
