"""safe_marl: safe multi-agent reinforcement learning on TorchRL."""

from safe_marl._version import __version__  # noqa: F401

import safe_marl.interop  # noqa: E402, F401  (registers the Gymnasium id "safe_marl/Reach-v0")
import safe_marl.structured_configs  # noqa: E402, F401  (registers the Hydra schemas conf/ composes from)
