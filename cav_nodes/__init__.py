"""Vehicle side of the stack: what a CAV runs, and nothing of the simulator.

The shared GRU agent network (:mod:`cav_nodes.agent_net`, the deployable half of QMIX), the
per-slot policies (baselines, untrained and trained networks: :mod:`cav_nodes.policies`),
checkpoints (:mod:`cav_nodes.checkpoint`) and the lifecycle CAV node (:mod:`cav_nodes.cav_node`),
plus the raw rclpy echo used as the ROS benchmark's baseline. It stands on :mod:`cav_core` and
:mod:`msgs_schema` only; the launcher that starts a whole stack is in :mod:`stack`.
"""
