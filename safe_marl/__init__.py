"""safe_marl: safe multi-agent reinforcement learning on TorchRL."""

__version__ = "0.1.0"
