"""ROS 2 bridge: one ROS 2 robot behind our robot interface, and the simulator as ROS 2 robots.

- :mod:`ros2bridge.convert`: pure functions between ROS messages' fields and our types
  (Twist, Odometry, LaserScan; frame offsets; scan resampling; REP-117 ranges). No rclpy.
- :mod:`ros2bridge.node`: an rclpy context, node and executor thread as a context manager.
- :mod:`ros2bridge.driver`: ``swarm driver ros2``, a :class:`simhost.driver.RobotDriver`
  that bridges one ROS 2 robot (``cmd_vel``, ``odom``, ``scan``) to the fleet.
- :mod:`ros2bridge.sim`: ``swarm sim --ros2``, every simulated robot as a ROS 2 robot.

rclpy is imported only inside :mod:`ros2bridge.node`, :mod:`ros2bridge.driver` and
:mod:`ros2bridge.sim` (the ``ros2`` extra); nothing in the core imports them.
"""
