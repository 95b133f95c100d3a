"""Maps for ROS 2 robots without a bridge (issue 13): map versions published under rmw_zenoh's conventions.

`cdr` writes the CDR bytes, `messages` turns a map version into a
nav_msgs/OccupancyGrid and a sensor_msgs/PointCloud2, `graph` spells
rmw_zenoh's keys, liveliness tokens and attachment, and `publisher` is the
service part that `skyfuse serve maps --ros2` runs.
"""
