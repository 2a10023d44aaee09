"""Simulated INTERACTION-format tracks on the real lanelet2 maps: routes and the traffic simulator."""
