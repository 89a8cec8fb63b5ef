"""A small ROS 2 robot for the tests: integrates ``cmd_vel`` (body-frame twist) at 50 Hz,
publishes ``odom`` (odom frame: where it started, REP-105) at 50 Hz and a 360-beam
``scan`` with no return (+inf) at 10 Hz, in namespace NS; no cmd_vel timeout of its own,
so what it does after an agent dies is the driver's watchdog's doing.

Every ``cmd_vel`` and, every 0.1 s, its pose go to ``--log`` as JSON lines
(``{"t": monotonic s, "cmd": [vx, vy, wz]}``, ``{"t": ..., "pose": [x, y, yaw]}``).
Faults on request: ``--nan-every N`` (every Nth odometry has a NaN position),
``--bad-scan-every N`` (every Nth scan has 100 ranges where its angles say 360),
``--odom-stops-after-moving S`` (no odometry from S s after the first non-zero cmd_vel). Runs until SIGTERM or ``--duration``.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import threading
import time

import rclpy
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import LaserScan


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--namespace", default="/r1")
    parser.add_argument("--log", required=True)
    parser.add_argument("--duration", type=float, default=120.0)
    parser.add_argument("--nan-every", type=int, default=0)
    parser.add_argument("--bad-scan-every", type=int, default=0)
    parser.add_argument("--odom-stops-after-moving", type=float, default=math.inf)
    args = parser.parse_args()

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("test_robot", namespace=args.namespace, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    lock = threading.Lock()
    twist = [0.0, 0.0, 0.0]
    moving_since = [math.inf]
    log = open(args.log, "w", buffering=1)

    def on_cmd(msg: Twist) -> None:
        values = [msg.linear.x, msg.linear.y, msg.angular.z]
        with lock:
            twist[:] = values
            if any(values) and moving_since[0] == math.inf:
                moving_since[0] = time.monotonic()
            log.write(json.dumps({"t": time.monotonic(), "cmd": values}) + "\n")

    node.create_subscription(Twist, "cmd_vel", on_cmd, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    odom_pub = node.create_publisher(Odometry, "odom", qos_profile_sensor_data)
    scan_pub = node.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
    spinner = threading.Thread(target=lambda: [executor.spin_once(timeout_sec=0.05) for _ in iter(stop.is_set, True)],
                               daemon=True)
    spinner.start()

    x = y = yaw = 0.0
    dt, k = 0.02, 0
    start = time.monotonic()
    while not stop.is_set() and time.monotonic() - start < args.duration:
        with lock:
            vx, vy, wz = twist
        x += (vx * math.cos(yaw) - vy * math.sin(yaw)) * dt
        y += (vx * math.sin(yaw) + vy * math.cos(yaw)) * dt
        yaw = math.atan2(math.sin(yaw + wz * dt), math.cos(yaw + wz * dt))
        k += 1
        now = node.get_clock().now().to_msg()
        if time.monotonic() - moving_since[0] < args.odom_stops_after_moving:
            odom = Odometry()
            odom.header.stamp, odom.header.frame_id, odom.child_frame_id = now, "odom", "base_link"
            odom.pose.pose.position.x = math.nan if args.nan_every and k % args.nan_every == 0 else x
            odom.pose.pose.position.y = y
            odom.pose.pose.orientation.z, odom.pose.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
            odom.twist.twist.linear.x, odom.twist.twist.linear.y, odom.twist.twist.angular.z = vx, vy, wz
            odom_pub.publish(odom)
        if k % 5 == 0:
            scan = LaserScan()
            scan.header.stamp, scan.header.frame_id = now, "base_link"
            scan.angle_min, scan.angle_increment = -math.pi, 2 * math.pi / 360
            scan.angle_max = -math.pi + 359 * scan.angle_increment
            scan.range_min, scan.range_max = 0.1, 12.0
            bad = args.bad_scan_every and (k // 5) % args.bad_scan_every == 0
            scan.ranges = [math.inf] * (100 if bad else 360)
            scan_pub.publish(scan)
        if k % 5 == 0:
            log.write(json.dumps({"t": time.monotonic(), "pose": [x, y, yaw]}) + "\n")
        time.sleep(max(0.0, start + k * dt - time.monotonic()))
    stop.set()
    spinner.join(timeout=2.0)
    executor.shutdown(timeout_sec=1.0)
    node.destroy_node()
    context.try_shutdown()
    log.close()


if __name__ == "__main__":
    main()
