"""rclpy adapters: each node converts messages to arrays, calls the core, and publishes."""
