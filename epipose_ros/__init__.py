"""ROS 2 adapter of epipose: thin rclpy nodes and the `epipose` command line over epipose_core."""
