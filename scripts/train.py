"""Train agents in the reach arena behind a safety layer: the thesis protocol by default.

    python scripts/train.py safety=rsgsm agents=2              # pre-train RSGSM, 10 epochs of IDDPG, evaluations
    python scripts/train.py -m safety=none,rasm,rsgsm seed=0,1  # a sweep (add hydra/launcher=joblib for parallel)
    python scripts/train.py resume=outputs/default/<run>        # continue from the run's last checkpoint
"""

import json
import os
import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from safe_marl.algorithms import DDPGAgents
from safe_marl.cli import check_output_dirs, user_errors_exit
from safe_marl.safety import PretrainSettings
from safe_marl.training import MetricsSink, Trainer, TrainSettings, make_logger


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ValueError(f"unknown device {name!r}; allowed: 'auto', 'cpu', 'cuda', 'cuda:N'") from None


def writable_run_dir() -> Path:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if not os.access(run_dir, os.W_OK):
        raise PermissionError(f"output directory {str(run_dir)!r} is not writable; set hydra.run.dir=PATH")
    return run_dir


def run_name(cfg: DictConfig) -> str:
    choices = HydraConfig.get().runtime.choices
    return f"{choices['env']}__{choices['safety']}__{choices['algo']}__{cfg.seed}"


def write_run_info(cfg: DictConfig, run_dir: Path, name: str) -> None:
    """``run.json``: what the report needs to group runs (setting, seed, agents), next to metrics.jsonl."""
    choices = HydraConfig.get().runtime.choices
    info = {"name": name, "experiment": cfg.experiment, "env": choices["env"], "safety": choices["safety"],
            "algo": choices["algo"], "seed": cfg.seed, "agents": cfg.agents,
            "solver": cfg.safety.get("solver"), "iterations": cfg.safety.get("iterations")}
    (run_dir / "run.json").write_text(json.dumps(info, indent=2))


def train(cfg: DictConfig, run_dir: Path, name: str) -> tuple[dict, Trainer]:
    """Build every part from the composed config and run the protocol; return the last eval and the trainer."""
    settings = TrainSettings(**OmegaConf.to_container(cfg.train))
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(int(cfg.threads))
    device = resolve_device(cfg.device)

    env = instantiate(cfg.env, device=device)
    eval_env = instantiate(cfg.env, device=device, num_envs=settings.eval_envs, seed=cfg.seed + 1)
    algo = instantiate(cfg.algo)  # validates before the (long) pre-training below
    build_safety = instantiate(cfg.safety)
    if cfg.resume is None:
        safety, pretrain_log = build_safety(env, save_to=run_dir / "safety_model.pt", progress=cfg.progress)
    else:  # the checkpoint carries the safety model
        safety, pretrain_log = build_safety(env, checkpoint=None, pretrain=PretrainSettings(epochs=0))
    agents = DDPGAgents(env, algo)
    logger = make_logger(cfg.logger.kind, run_dir, name, cfg.logger.project, cfg.experiment, cfg.logger.mode)
    sink = MetricsSink(run_dir, logger)
    trainer = Trainer(env, eval_env, agents, safety, settings, run_dir, sink, seed=cfg.seed,
                      collector=cfg.collector.kind, workers=cfg.collector.workers, progress=cfg.progress)
    if pretrain_log is not None:
        trainer.log_pretraining(pretrain_log)
    try:
        final = trainer.run(resume=cfg.resume)
    finally:
        sink.close()
    return final, trainer


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
@user_errors_exit
def main(cfg: DictConfig) -> dict:
    run_dir, name = writable_run_dir(), run_name(cfg)
    write_run_info(cfg, run_dir, name)
    final, _ = train(cfg, run_dir, name)
    summary = ", ".join(f"{k.split('/', 1)[1]}={v:.3g}" for k, v in final.items())
    print(f"{name}: {summary}\nrun directory: {run_dir}")
    return final


if __name__ == "__main__":
    check_output_dirs(sys.argv[1:])
    main()
