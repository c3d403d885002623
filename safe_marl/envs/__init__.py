"""The reach arena of the thesis as a TorchRL multi-agent environment, with PyBullet and torch backends."""

from safe_marl.contract import SafeEnvError, SafeEnvSpec, SafetyMetadata, check_safe_env
from safe_marl.envs.params import ArenaParams
from safe_marl.envs.reach import ReachEnv

__all__ = ["ArenaParams", "ReachEnv", "SafeEnvError", "SafeEnvSpec", "SafetyMetadata", "check_safe_env"]
