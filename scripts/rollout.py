"""Random-policy rollout of the reach arena: prints per-agent rewards, violations and failures; writes no files.

    python scripts/rollout.py                       # 2 agents, torch backend, 1200 steps
    python scripts/rollout.py agents=3 env.backend=pybullet env.num_envs=4 rollout.steps=600
"""

import hydra
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from safe_marl.cli import user_errors_exit
from safe_marl.envs.summary import summarise_rollout
from safe_marl.structured_configs import register_configs


@hydra.main(config_path="../conf", config_name="rollout", version_base="1.3")
@user_errors_exit
def main(cfg: DictConfig) -> None:
    if int(cfg.rollout.steps) < 1:
        raise ValueError(f"rollout.steps must be >= 1, got {cfg.rollout.steps}")
    torch.manual_seed(cfg.seed)
    env = instantiate(cfg.env)
    with torch.no_grad():
        data = env.rollout(int(cfg.rollout.steps), break_when_any_done=False)  # uniform random actions
    env.close()
    print(f"random policy, {env.n_agents} agent(s), backend={env.backend}, {env.num_envs} env(s) x {data.shape[1]} steps")
    print(summarise_rollout(data))


if __name__ == "__main__":
    register_configs()  # before Hydra composes conf/, which starts from the library's schemas
    main()
