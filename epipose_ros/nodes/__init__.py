"""The rclpy nodes, one module per `ros2 run` executable."""
