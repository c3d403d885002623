"""Train agents in the reach arena behind a safety layer: the thesis protocol by default.

    python scripts/train.py safety=rsgsm agents=2              # pre-train RSGSM, 10 epochs of IDDPG, evaluations
    python scripts/train.py -m safety=none,rasm,rsgsm seed=0,1  # a sweep (add hydra/launcher=joblib for parallel)
    python scripts/train.py resume=outputs/default/<run>        # continue from the run's last checkpoint, with
                                                                # the overrides the run was started with

Every setting is checked (and a resume checkpoint read and compared) before anything is written, so a failed
command leaves an existing run folder exactly as it was.
"""

import json
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from safe_marl.algorithms import DDPGAgents, DDPGSettings
from safe_marl.cli import check_output_dirs, one_line_warnings, user_errors_exit, with_recorded_overrides
from safe_marl.envs import ReachEnv
from safe_marl.safety import PretrainSettings
from safe_marl.training import COLLECTORS, MetricsSink, Trainer, TrainSettings, make_logger
from safe_marl.training.checkpoint import SETTINGS_FILE, Checkpoint, read_checkpoint
from safe_marl.training.logging import METRICS_FILE, check_logger
from safe_marl.training.records import (FAMILIES, code_version, plain_settings, resume_mismatches, setting_name,
                                       write_json_atomic)
from safe_marl.validation import require_int

logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines break into the progress bar


class RunFinished(Exception):
    """Resuming a run that already trained every epoch asked for."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"unknown device {name!r}; allowed: 'auto', 'cpu', 'cuda', 'cuda:N'") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"device={name!r} but no CUDA GPU is available; use device=cpu or device=auto")
        if device.index is not None and device.index >= count:
            raise ValueError(f"device={name!r} but only {count} CUDA GPU(s) are available (cuda:0..cuda:{count - 1})")
    elif device.type != "cpu":
        raise ValueError(f"unknown device {name!r}; allowed: 'auto', 'cpu', 'cuda', 'cuda:N'")
    return device


def resolve_update_threads(value) -> int:
    """``update_threads``: an integer >= 1, or ``auto``: the CPU cores this process may use, divided by the jobs a
    joblib multirun runs at once (``hydra.launcher.n_jobs``; negative counts as joblib reads it, -1 = all cores)."""
    if value != "auto":
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"update_threads must be 'auto' or an integer >= 1, got {value!r}")
        return value
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    jobs = 1
    if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
        n_jobs = OmegaConf.select(HydraConfig.get(), "launcher.n_jobs", default=None)
        if isinstance(n_jobs, int) and n_jobs != 0:
            jobs = n_jobs if n_jobs > 0 else max(cores + 1 + n_jobs, 1)
    return max(cores // jobs, 1)


def writable_run_dir() -> Path:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if not os.access(run_dir, os.W_OK):
        raise PermissionError(f"output directory {str(run_dir)!r} is not writable; set hydra.run.dir=PATH")
    return run_dir


def choices(cfg: DictConfig) -> dict[str, str]:
    """The config group choices (``env``, ``safety``, ``algo``) of this run."""
    if HydraConfig.initialized():
        return dict(HydraConfig.get().runtime.choices)
    # composed without a Hydra run (tests, notebooks): name the groups after the settings
    return {"env": "reach", "safety": cfg.safety.model, "algo": "maddpg" if cfg.algo.centralised else "iddpg"}


def run_info(cfg: DictConfig, settings: dict) -> dict:
    """``run.json``: what the report groups runs by (setting, seed, agents) and every recorded setting."""
    chosen = choices(cfg)
    solver, iterations = cfg.safety.get("solver"), cfg.safety.get("iterations")
    signal_model = cfg.safety.get("signal_model")
    setting = (setting_name(chosen["safety"], solver, iterations, signal_model) if cfg.safety.model != "none"
               else chosen["safety"])
    protocol = {family: chosen.get(f"protocol/{family}", "text") for family in FAMILIES}
    return {"name": f"{chosen['env']}__{setting}__{chosen['algo']}__{cfg.seed}", "study": cfg.study,
            "env": chosen["env"], "safety": setting, "safety_preset": chosen["safety"], "algo": chosen["algo"],
            "seed": cfg.seed, "agents": cfg.agents, "solver": solver, "iterations": iterations,
            "signal_model": signal_model, "reward": cfg.env.reward, "protocol": protocol, "config": settings,
            "code": code_version(),
            # what `resume=` puts back in front of the resuming command line
            "overrides": list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []}


@dataclass
class Plan:
    """Everything a run needs, built and checked before anything is written."""

    settings: TrainSettings
    env: ReachEnv
    eval_env: ReachEnv
    algo: DDPGSettings
    build_safety: object
    safety: object  # the resumed layer (its model comes from the checkpoint), or None until pre-trained
    checkpoint: Checkpoint | None
    info: dict
    wandb_mode: str | None
    update_threads: int


def check_resume(checkpoint: Checkpoint, settings: dict, epochs: int) -> None:
    """A resumed run must match the checkpoint's recorded settings; one line names every mismatch."""
    where = str(checkpoint.directory)
    if checkpoint.settings is None or "config" not in checkpoint.settings:
        raise ValueError(f"resume checkpoint {where!r} has no recorded settings ({SETTINGS_FILE}); it was not "
                         "written by scripts/train.py")
    recorded = checkpoint.settings["config"]
    mismatched = resume_mismatches(recorded, settings)
    if mismatched:
        was, now = recorded.get("safety", {}).get("model"), settings["safety"]["model"]
        raise ValueError(f"resume checkpoint {where!r} was made for {recorded.get('agents')} agent(s) with safety "
                         f"model {was!r}; this run has {settings['agents']} agent(s) with {now!r}; settings that "
                         f"differ: {', '.join(mismatched)}")
    done = checkpoint.state["counters"]["epoch"]
    if done >= epochs:
        raise RunFinished(f"{where} has already trained {done} of train.epochs={epochs} epoch(s): nothing to do "
                          "(raise train.epochs to train on)")


def prepare(cfg: DictConfig, run_dir: Path) -> Plan:
    """The one validation pass: every setting built and checked, the resume checkpoint read and compared.

    Writes nothing, so a failed command leaves ``run_dir`` exactly as it was.
    """
    settings = plain_settings(OmegaConf.to_container(cfg, resolve=True))
    train = TrainSettings(**OmegaConf.to_container(cfg.train))
    require_int("threads", cfg.threads)
    update_threads = resolve_update_threads(cfg.update_threads)
    device = resolve_device(cfg.device)
    if cfg.collector.kind not in COLLECTORS:
        raise ValueError(f"unknown collector {cfg.collector.kind!r}; allowed: {', '.join(map(repr, COLLECTORS))}")
    require_int("collector.workers", cfg.collector.workers)
    wandb_mode = check_logger(cfg.logger.kind, cfg.logger.mode)
    checkpoint = read_checkpoint(cfg.resume) if cfg.resume is not None else None
    holds_run = any((run_dir / name).exists() for name in (SETTINGS_FILE, METRICS_FILE, "checkpoints"))
    own = checkpoint is not None and run_dir.resolve() in checkpoint.directory.resolve().parents
    if holds_run and not own:
        raise ValueError(f"run directory {str(run_dir)!r} already holds a run; resume={str(run_dir)} continues it, "
                         "or choose another hydra.run.dir")
    if checkpoint is not None:
        check_resume(checkpoint, settings, train.epochs)
    env = instantiate(cfg.env, device=device)
    eval_env = instantiate(cfg.env, device=device, num_envs=train.eval_envs, seed=cfg.seed + 1)
    algo = instantiate(cfg.algo)
    build_safety = instantiate(cfg.safety)  # validates the pre-training settings
    # a layer without pre-training validates model, solver, iterations, hidden (and loads safety.checkpoint)
    safety, _ = build_safety(env, checkpoint=None if checkpoint else cfg.safety.get("checkpoint"),
                             pretrain=PretrainSettings(epochs=0), save_to=None, progress=False)
    if -(-train.eval_steps // train.eval_envs) < env.params.max_steps:
        print(f"warning: train.eval_steps={train.eval_steps} over train.eval_envs={train.eval_envs} is "
              f"{-(-train.eval_steps // train.eval_envs)} steps per env, fewer than an episode "
              f"(env.max_steps={env.params.max_steps}): evaluations whose episodes do not end report no eval reward",
              file=sys.stderr)
    return Plan(train, env, eval_env, algo, build_safety, safety if checkpoint else None, checkpoint,
                run_info(cfg, settings), wandb_mode, update_threads)


def train(cfg: DictConfig, run_dir: Path, name: str | None = None) -> tuple[dict, Trainer]:
    """Check every part of the composed config, then run the protocol; return the last eval and the trainer."""
    plan = prepare(cfg, run_dir)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(int(cfg.threads))
    name = name or plan.info["name"]
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / SETTINGS_FILE, plan.info)
    if plan.checkpoint is None:
        safety, pretrain_log = plan.build_safety(plan.env, save_to=run_dir / "safety_model.pt", progress=cfg.progress)
        history = None
    else:  # the checkpoint carries the safety model and the metrics so far
        safety, pretrain_log, history = plan.safety, None, plan.checkpoint.metrics_file
    agents = DDPGAgents(plan.env, plan.algo)
    logger = make_logger(cfg.logger.kind, run_dir, name, cfg.logger.project, cfg.study, plan.wandb_mode)
    sink = MetricsSink(run_dir, logger, history=history)
    trainer = Trainer(plan.env, plan.eval_env, agents, safety, plan.settings, run_dir, sink, seed=cfg.seed,
                      collector=cfg.collector.kind, workers=cfg.collector.workers, progress=cfg.progress,
                      update_threads=plan.update_threads)
    if pretrain_log is not None:
        trainer.log_pretraining(pretrain_log)
    try:
        final = trainer.run(resume=plan.checkpoint.directory if plan.checkpoint else None)
    finally:
        sink.close()
    return final, trainer


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
@user_errors_exit
def main(cfg: DictConfig) -> dict:
    one_line_warnings()
    run_dir = writable_run_dir()
    made_now = not any(run_dir.iterdir())  # Hydra made it for this command
    try:
        final, trainer = train(cfg, run_dir)
    except BaseException as exc:
        if made_now and not any(run_dir.iterdir()):
            run_dir.rmdir()  # a command that did nothing leaves no empty folder behind
        if isinstance(exc, RunFinished):
            print(exc)
            return {}
        raise
    name = json.loads((run_dir / SETTINGS_FILE).read_text())["name"]
    if not any(k.startswith("eval/episode_reward/") for k in final):
        print(f"warning: no evaluation episode ended within train.eval_steps={cfg.train.eval_steps} "
              f"(over train.eval_envs={cfg.train.eval_envs}); the summary has no eval reward", file=sys.stderr)
    summary = ", ".join(f"{k.split('/', 1)[1]}={v:.3g}" for k, v in final.items())
    print(f"{name}: {summary}\nrun directory: {run_dir}")
    return final


if __name__ == "__main__":
    check_output_dirs(sys.argv[1:])
    sys.argv[1:] = with_recorded_overrides(sys.argv[1:])
    main()
