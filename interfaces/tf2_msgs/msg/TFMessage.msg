# tf2_msgs/msg/TFMessage as ros2/geometry2 defines it (tf2_msgs, jazzy branch, BSD-3-Clause):
# the same field, so that its type hash equals the upstream one.

geometry_msgs/TransformStamped[] transforms
