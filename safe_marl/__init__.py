"""safe_marl: safe multi-agent reinforcement learning on TorchRL."""

__version__ = "0.1.0"

import safe_marl.interop  # noqa: E402, F401  (registers the Gymnasium id "safe_marl/Reach-v0")
