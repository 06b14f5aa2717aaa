"""The launcher's lifecycle manager: drives managed nodes to *active* through their services.

Like nav2's lifecycle manager (and ``launch_ros``' lifecycle events): for every managed node
(the CAV nodes and the recorder) it asks ``/<name>/get_state`` and requests the next transition
on ``/<name>/change_state`` (``configure`` from *unconfigured*, ``activate`` from *inactive*) until
the node is active. Asking the state before every request makes it safe to retry: a request or
an answer lost while a respawned node's services are still being discovered is simply asked
again. A request can also arrive late, after its retry (a lossy link between hosts, where the
reliable transport repairs it): every request names its transition by label as well as by id, so
one that no longer fits the node's state is refused (``success`` false) instead of raising in
the node, and a refused ``configure`` counts as a failure only if the node is still
*unconfigured* when asked next (the launcher then reads the reason from its log). The manager
never blocks: the launcher calls :meth:`LifecycleManager.poll` from its supervision loop.

It also watches the latched ``/intersection/spec``: a run description with another run id than
this launch's is a second stack on the same ROS domain.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.node import Node
from std_msgs.msg import String

from cav_core.spec import RunDescription
from msgs_schema import topics
from msgs_schema.ros_types import LATCHED_QOS

REQUEST_TIMEOUT_S = 3.0
"""A request unanswered for this long is asked again (after a fresh state query)."""
NEXT_TRANSITION = {
    "unconfigured": (Transition.TRANSITION_CONFIGURE, "configure"),
    "inactive": (Transition.TRANSITION_ACTIVATE, "activate"),
}


@dataclass
class ManagedNode:
    """One managed node and where the manager is with it."""

    name: str
    get_state: Any
    change_state: Any
    label: str = "unknown"
    """Last known lifecycle state (``unknown`` until asked)."""
    failed: str | None = None
    """Why the node cannot be brought up (its ``configure`` failed)."""
    refused_configure: bool = False
    """The last ``configure`` answered ``success`` false: a failure if the node is still
    unconfigured, a late duplicate if it is not."""
    pending: Any = None
    pending_kind: str = ""
    pending_since: float = 0.0

    @property
    def active(self) -> bool:
        return self.label == "active"


class LifecycleManager(Node):
    """Brings a set of managed nodes to *active*; see the module docstring."""

    def __init__(self, names: list[str], run_id: str) -> None:
        super().__init__("cav_launch_lifecycle_manager")
        self.run_id = run_id
        self.managed = {
            name: ManagedNode(
                name,
                self.create_client(GetState, f"/{name}/get_state"),
                self.create_client(ChangeState, f"/{name}/change_state"),
            )
            for name in names
        }
        self.foreign: str | None = None
        self.start_pub = self.create_publisher(String, topics.START_TOPIC, LATCHED_QOS)
        self.create_subscription(String, topics.SPEC_TOPIC, self._on_spec, LATCHED_QOS)

    def _on_spec(self, msg: String) -> None:
        run_id = RunDescription.run_id_of(msg.data)
        if run_id != self.run_id:
            self.foreign = run_id

    def restart(self, name: str) -> None:
        """The node's process was started again: bring the new one up from scratch."""
        node = self.managed[name]
        node.label, node.failed, node.pending, node.pending_kind = "unknown", None, None, ""
        node.refused_configure = False

    def all_active(self) -> bool:
        return all(n.active for n in self.managed.values())

    def failures(self) -> dict[str, str]:
        return {n.name: n.failed for n in self.managed.values() if n.failed is not None}

    def publish_start(self) -> None:
        """Let the bridge of this run take its first step."""
        self.start_pub.publish(String(data=self.run_id))

    def poll(self) -> None:
        """Advance every node by at most one request; call it between spins."""
        now = time.monotonic()
        for node in self.managed.values():
            if node.active or node.failed is not None:
                continue
            if node.pending is not None:
                if node.pending.done():
                    self._answered(node)
                elif now - node.pending_since > REQUEST_TIMEOUT_S:
                    # Unanswered: it may still have happened, so ask the state before retrying.
                    node.pending, node.pending_kind, node.label = None, "", "unknown"
                continue
            if not node.get_state.service_is_ready():
                continue
            # ``label`` is only known right after a state query (every answer and every timeout
            # resets it), so a transition is requested only from a freshly asked state.
            if node.label in NEXT_TRANSITION:
                transition_id, label = NEXT_TRANSITION[node.label]
                node.pending = node.change_state.call_async(  # by label too: see the docstring
                    ChangeState.Request(transition=Transition(id=transition_id, label=label))
                )
                node.pending_kind = label
            else:
                node.pending = node.get_state.call_async(GetState.Request())
                node.pending_kind = "get_state"
            node.pending_since = now

    @staticmethod
    def _answered(node: ManagedNode) -> None:
        """Take the answer of ``node``'s pending request into what the manager knows of it."""
        result = node.pending.result()
        kind = node.pending_kind
        node.pending, node.pending_kind = None, ""
        if result is None:
            return
        if kind == "get_state":
            node.label = str(result.current_state.label)
            if node.refused_configure and node.label == "unconfigured":
                node.failed = "configure failed"
            node.refused_configure = False
            return
        node.refused_configure = not result.success and kind == "configure"
        node.label = "unknown"  # ask again before the next request
