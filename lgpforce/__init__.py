"""lgpforce: a Logic-Geometric-Programming planner for multi-stage forceful manipulation."""

__version__ = "0.1.0"
