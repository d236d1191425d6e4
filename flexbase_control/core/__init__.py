"""The mathematics: model, stiffness, coordinates, laws, estimation, safety and the controller core; no ROS."""
