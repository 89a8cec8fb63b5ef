"""swarm: safe, distributed, learning-enhanced predictive control for quadruped teams."""

__version__ = "0.1.0"
