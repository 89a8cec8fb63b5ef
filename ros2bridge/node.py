"""One rclpy node in its own context, spun by a background thread; a context manager.

The context is private (not rclpy's global one) and installs no signal handlers, so our
processes keep their own SIGINT/SIGTERM handling (``swarmlink.lifecycle``) and a process
may hold a node and a Zenoh session side by side. The domain comes from ``ROS_DOMAIN_ID``
unless given. Subscription callbacks run on the spin thread.

QoS as robots use it: :func:`sensor_qos` (best effort, keep last 5: a late odometry or
scan sample is worth nothing, and a best-effort reader also matches a reliable writer)
and :func:`command_qos` (reliable, keep last 10: ``cmd_vel`` as teleop and navigation
publish it).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

log = logging.getLogger(__name__)

SPIN_PERIOD_S = 0.05  # how long one spin waits for work; bounds the time close() takes


def sensor_qos() -> Any:
    from rclpy.qos import qos_profile_sensor_data

    return qos_profile_sensor_data


def command_qos() -> Any:
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


class RosNode:
    """``node``: the rclpy node named ``name`` in ``namespace`` (topics relative to it).
    ``domain_id``: None takes ``ROS_DOMAIN_ID`` (else 0)."""

    def __init__(self, name: str, namespace: str = "", domain_id: int | None = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        try:
            self.node = rclpy.create_node(name, namespace=namespace, context=self.context,
                                          start_parameter_services=False, use_global_arguments=False)
            self._executor = SingleThreadedExecutor(context=self.context)
            self._executor.add_node(self.node)
        except BaseException:
            self.context.try_shutdown()
            raise
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f"ros-{name}", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        while not self._stop.is_set() and self.context.ok():
            try:
                self._executor.spin_once(timeout_sec=SPIN_PERIOD_S)
            except ExternalShutdownException:
                return
            except Exception:  # one bad callback must not end the robot's input
                log.exception("ROS callback failed")

    def now_msg(self) -> Any:
        """The node's clock now as a ``builtin_interfaces/Time`` (a header stamp)."""
        return self.node.get_clock().now().to_msg()

    def __enter__(self) -> "RosNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop spinning, destroy the node, shut the context down (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()
