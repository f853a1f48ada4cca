"""Shared, ROS-free helpers: configuration files and their lookup."""
