"""adaptdrive: meta-reinforcement learning for adaptive autonomous driving."""

__version__ = "0.1.0"
