"""The composition root: a composed config in, a trained run out (what ``scripts/train.py`` runs under Hydra).

    from hydra import compose, initialize_config_dir
    import safe_marl
    from safe_marl.run import train

    with initialize_config_dir(config_dir="/path/to/conf", version_base="1.3"):
        cfg = compose("config", overrides=["safety=rsgsm", "agents=2"])
    final, trainer = train(cfg, Path("outputs/my_run"))

This is the one library module that reads a composed config (an OmegaConf ``DictConfig``, Hydra's or one's
own): its job is to turn one into the typed objects every other module takes (``instantiate`` builds each part
from its ``_target_``, which comes from ``conf/`` and the command line, never from a run's files). What Hydra's
run knows beyond the config (the group choices, the command line's overrides, a sweep launcher's parallel
jobs) comes in a :class:`RunContext`; without one, the choices are read off the settings.

Every setting is checked (and a resume checkpoint read and compared) before anything is written, so a failed
call leaves an existing run folder exactly as it was.
"""

import logging
import shutil
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from safe_marl.algorithms import DDPGSettings, build_learner, check_learner
from safe_marl.diskio import remove_stale_tmp
from safe_marl.envs import ReachEnv
from safe_marl.safety import PretrainSettings
from safe_marl.training import COLLECTORS, MetricsSink, Trainer, TrainSettings
from safe_marl.training.checkpoint import (SETTINGS_FILE, STATE_FILE, SUMS_FILE, Checkpoint, checkpoint_dirs,
                                          read_checkpoint, remove_partial_checkpoints)
from safe_marl.training.logging import METRICS_FILE, check_logger, make_run_logger, run_id
from safe_marl.training.records import (FAMILIES, algo_name, code_version, plain_settings, protocol_variant,
                                       resume_mismatches, setting_name, write_json_atomic)
from safe_marl.training.threads import UpdateThreads, usable_cores
from safe_marl.validation import require_flag, require_int, require_seed

logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines break into the progress bar


class RunFinished(Exception):
    """Resuming a run that already trained every epoch asked for."""


@dataclass(frozen=True)
class RunContext:
    """What a Hydra run knows beyond its config (``scripts/train.py`` reads it off ``HydraConfig``).

    Attributes:
        choices: the config group choices (``{"env": "reach", "safety": "rsgsm", "algo": "iddpg", ...}``);
            ``None``: read off the settings (:func:`choices`).
        overrides: the command line's overrides, which ``resume=`` puts back in front of a resuming command.
        launcher: a sweep's launcher settings (``_target_``, ``n_jobs``, ``cpus_per_task``), ``None`` for one run:
            what ``update_threads=auto`` divides the cores by.
    """

    choices: dict[str, str] | None = None
    overrides: tuple[str, ...] = ()
    launcher: dict | None = field(default=None)


def resolve_device(name: str) -> torch.device:
    """The torch device that ``device=`` names, checked against the GPUs this machine has.

    Args:
        name: ``"auto"`` (CUDA where available, else the CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.

    Returns:
        The ``torch.device``.

    Raises:
        ValueError: an unknown name, a CUDA device without a CUDA GPU, or an index past the GPUs there are.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):  # TypeError: not a string (device=null, device=1.5)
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


def resolve_update_threads(value, launcher: dict | None = None) -> UpdateThreads:
    """``update_threads``: an integer >= 1 (every update on that many threads), or ``auto``: each update on 1 thread
    or on this run's share of the cores, whichever the run measures faster (:class:`UpdateThreads`), so that a busy
    machine never gets the collapsing count. The share is the CPU cores this process may use, divided by the jobs
    that run at once: a joblib multirun's ``hydra.launcher.n_jobs`` (negative counts as joblib reads it, -1 = all
    cores); a submitit job's ``hydra.launcher.cpus_per_task``, and without it 1 for ``submitit_local`` (it starts
    every job of the sweep at once) and the process's CPUs for Slurm (which pins a job to its allocation).

    Args:
        value: ``update_threads``: an integer ``>= 1`` or ``"auto"``.
        launcher: the sweep's launcher settings (:attr:`RunContext.launcher`), ``None`` for a single run.

    Returns:
        A fixed :class:`UpdateThreads` for an integer; for ``auto`` an adaptive one whose most is the share
            (at least 1, at most the usable cores).

    Raises:
        ValueError: ``value`` is neither ``"auto"`` nor an integer ``>= 1`` (a bool is refused).
    """
    if value != "auto":
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"update_threads must be 'auto' or an integer >= 1, got {value!r}")
        return UpdateThreads(value, adaptive=False)
    cores = usable_cores()
    share = cores
    if launcher is not None:
        target = str(launcher.get("_target_") or "")
        n_jobs, cpus = launcher.get("n_jobs"), launcher.get("cpus_per_task")
        if "submitit" in target:
            share = cpus if isinstance(cpus, int) and cpus > 0 else (1 if "LocalLauncher" in target else cores)
        elif isinstance(n_jobs, int) and n_jobs != 0:
            share = cores // (n_jobs if n_jobs > 0 else max(cores + 1 + n_jobs, 1))
    return UpdateThreads(max(min(share, cores), 1), adaptive=True)


def choices(cfg: DictConfig, context: RunContext | None = None) -> dict[str, str]:
    """The config group choices (``env``, ``safety``, ``algo``) of this run: the context's, or, composed without a
    Hydra run (tests, notebooks), named after the settings.

    Args:
        cfg: the composed config; read only without choices in ``context`` (``algo.centralised``,
            ``algo.lagrangian``, ``algo.policy_delay``, ``safety.model``).
        context: the Hydra run's context; its ``choices`` win where set.

    Returns:
        A copy of the context's choices, else ``{"env": "reach", "safety": <safety.model>, "algo": <algo>}`` with
            ``algo`` one of ``iddpg``, ``maddpg``, ``iddpg_lag``, ``maddpg_lag`` or ``td3``.
    """
    if context is not None and context.choices is not None:
        return dict(context.choices)
    algo = ("maddpg" if cfg.algo.centralised else "iddpg") + ("_lag" if cfg.algo.get("lagrangian") else "")
    algo = "td3" if "policy_delay" in cfg.algo else algo
    return {"env": "reach", "safety": cfg.safety.model, "algo": algo}


def run_info(cfg: DictConfig, settings: dict, checkpoint: Checkpoint | None = None,
             context: RunContext | None = None) -> dict:
    """``run.json``: what the report groups runs by (setting, seed, agents, protocol) and every recorded setting.

    The name is ``env__setting__algo[__protocol]__seed`` (the protocol variant left out for plain ``text``);
    ``wandb_id`` is the resumed run's, so a resumed run continues its wandb run, or a new one.

    Args:
        cfg: the composed config.
        settings: every recorded setting (the resolved config as plain containers), stored under ``"config"``.
        checkpoint: the resume checkpoint, whose recorded ``wandb_id`` is kept; ``None`` for a new run.
        context: the Hydra run's context: its choices name the run, its overrides are recorded.

    Returns:
        The ``run.json`` dict: ``name``, ``study``, ``env``, ``safety`` (the setting's name), ``safety_preset``,
            ``algo``, ``seed``, ``agents``, ``solver``, ``iterations``, ``signal_model``, ``reward``, ``protocol``
            (a variant per family), ``config``, ``code``, ``wandb_id`` and ``overrides``.
    """
    chosen = choices(cfg, context)
    algo = algo_name(chosen["algo"], cfg.algo.get("lagrangian"), cfg.algo.get("cost_limit"), cfg.algo.get("cost"),
                     cfg.get("loss", {}).get("kind"))
    solver, iterations = cfg.safety.get("solver"), cfg.safety.get("iterations")
    signal_model = cfg.safety.get("signal_model")
    setting = (setting_name(chosen["safety"], solver, iterations, signal_model) if cfg.safety.model != "none"
               else chosen["safety"])
    protocol = {family: chosen.get(f"protocol/{family}", "text") for family in FAMILIES}
    variant = protocol_variant(protocol)
    suffix = "" if variant == "text" else f"__{variant}"
    recorded_id = (checkpoint.settings or {}).get("wandb_id") if checkpoint is not None else None
    return {"name": f"{chosen['env']}__{setting}__{algo}{suffix}__{cfg.seed}", "study": cfg.study,
            "env": chosen["env"], "safety": setting, "safety_preset": chosen["safety"], "algo": algo,
            "seed": cfg.seed, "agents": cfg.agents, "solver": solver, "iterations": iterations,
            "signal_model": signal_model, "reward": cfg.env.get("reward"), "protocol": protocol, "config": settings,
            "code": code_version(), "wandb_id": run_id(recorded_id),
            # what `resume=` puts back in front of the resuming command line
            "overrides": list(context.overrides) if context is not None else []}


@dataclass
class Plan:
    """Everything a run needs, built and checked before anything is written (what :func:`prepare` returns).

    Attributes:
        settings: the training settings (``train``).
        env: the training env.
        eval_env: the evaluation env (``train.eval_envs`` envs, seeded ``seed + 1``).
        algo: the learner's settings (``algo``).
        build_safety: the instantiated ``safety`` builder, called as ``build_safety(env, ...)`` to pre-train or
            load the layer.
        safety: the resumed run's layer (its model is then loaded from the checkpoint), or ``None`` until the
            layer is pre-trained.
        checkpoint: the resume checkpoint, or ``None`` for a run from scratch.
        info: what ``run.json`` records (:func:`run_info`).
        wandb_mode: the wandb mode the logger will use, or ``None`` for another logger.
        update_threads: the learner's update threads (:func:`resolve_update_threads`).
        replaces: ``run_dir`` holds a run that stopped before its first checkpoint: its files are removed first.
    """

    settings: TrainSettings
    env: ReachEnv
    eval_env: ReachEnv
    algo: DDPGSettings
    build_safety: object
    safety: object  # the resumed layer (its model comes from the checkpoint), or None until pre-trained
    checkpoint: Checkpoint | None
    info: dict
    wandb_mode: str | None
    update_threads: UpdateThreads
    replaces: bool = False  # run_dir holds a run that stopped before its first checkpoint: remove its files first


def check_resume(checkpoint: Checkpoint, settings: dict, epochs: int) -> None:
    """A resumed run must match the checkpoint's recorded settings; one line names every mismatch.

    Args:
        checkpoint: the resume checkpoint (its recorded ``run.json`` and its state's epoch counter).
        settings: this run's recorded settings, as :func:`run_info` stores them under ``"config"``.
        epochs: ``train.epochs`` of this run.

    Raises:
        ValueError: the checkpoint has no recorded settings, or they differ from ``settings`` (each mismatch
            as ``key=recorded (now requested)``).
        RunFinished: the checkpoint has already trained ``epochs`` epochs or more.
    """
    where = str(checkpoint.directory)
    if checkpoint.settings is None or "config" not in checkpoint.settings:
        raise ValueError(f"resume checkpoint {where!r} has no recorded settings ({SETTINGS_FILE}); it was not "
                         "written by scripts/train.py")
    recorded = checkpoint.settings["config"]
    mismatched = resume_mismatches(recorded, settings)
    if mismatched:  # "key=recorded (now requested)" for each setting that differs, and only those
        raise ValueError(f"resume checkpoint {where!r} was made with other settings: {', '.join(mismatched)}")
    done = checkpoint.state["counters"]["epoch"]
    if done >= epochs:
        raise RunFinished(f"{where} has already trained {done} of train.epochs={epochs} epoch(s): nothing to do "
                          "(raise train.epochs to train on)")


# What the constraint model's pre-training met (safe_marl.safety.pretrain.Exposure): its violations and failures,
# which a comparison charges to the layer
PRETRAIN_FILE = "pretrain.json"
# What a run writes into its directory (the logger's folders included): what a replacing run removes first.
RUN_FILES = (SETTINGS_FILE, METRICS_FILE, METRICS_FILE + ".tmp", "timing.json", "safety_model.pt", PRETRAIN_FILE,
             "checkpoints", "csv", "tensorboard", "wandb")


# The files of a run folder written under a temporary name and renamed (safe_marl.diskio): a temporary one that a
# killed run left is removed on the next start or resume.
RENAMED_FILES = (SETTINGS_FILE, METRICS_FILE, "timing.json", "safety_model.pt", PRETRAIN_FILE)


def remove_partial_writes(run_dir: Path) -> None:
    """Remove, with a warning each, what writes killed mid-way left in ``run_dir`` (``.run.json.tmp``,
    ``checkpoints/epoch_003.tmp/``, ...); none of it was read (every reader lists final names only).

    Args:
        run_dir: the run folder; the temporary names of :data:`RENAMED_FILES` and partial checkpoints go.
    """
    remove_stale_tmp(run_dir, RENAMED_FILES)
    remove_partial_checkpoints(run_dir)


def unstarted(path: Path) -> bool:
    """``path`` is a run directory that holds a ``run.json`` but no checkpoint yet (a run killed in pre-training or
    its first epoch): nothing in it can be continued. A checkpoint directory (which holds a copy of run.json) is
    never one, whatever it lacks.

    Args:
        path: a folder (a ``resume=`` path or the run folder).

    Returns:
        ``True`` where ``path`` holds ``run.json``, is no checkpoint directory and has no checkpoint.
    """
    is_checkpoint = path.parent.name == "checkpoints" or any((path / name).exists() for name in
                                                             (STATE_FILE, SUMS_FILE, "carrier", "buffer"))
    return (path / SETTINGS_FILE).is_file() and not is_checkpoint and not checkpoint_dirs(path)


def remove_run_files(run_dir: Path) -> None:
    """Remove the files a run wrote into ``run_dir`` (:data:`RUN_FILES`), leaving anything else there.

    Args:
        run_dir: the run folder; a folder among :data:`RUN_FILES` is removed with its content, a link as a link.
    """
    for name in RUN_FILES:
        path = run_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def prepare(cfg: DictConfig, run_dir: Path, context: RunContext | None = None) -> Plan:
    """The one validation pass: every setting built and checked, the resume checkpoint read and compared.

    Writes nothing, so a failed command leaves ``run_dir`` exactly as it was. It prints a warning to stderr for
    a setting that is ignored or looks wrong (``train.stagger`` under a TorchRL collector, a ``resume=`` run or a
    run folder that stopped before its first checkpoint, evaluations shorter than an episode).

    Args:
        cfg: the composed config.
        run_dir: the run folder; one that holds another run is refused, one that holds this run's checkpoint
            (``resume=`` inside it) is continued, one that stopped before its first checkpoint is replaced.
        context: what the Hydra run knows beyond ``cfg`` (:class:`RunContext`).

    Returns:
        The :class:`Plan`: settings, envs, learner settings, the safety builder (and the resumed layer), the
            checkpoint, ``run.json``'s content, the wandb mode and the update threads.

    Raises:
        ValueError: a bad setting (``train``, threads, seed, device, collector, logger, learner, layer), a
            ``run_dir`` that already holds another run, or a resume checkpoint that does not match
            (:func:`check_resume`).
        FileNotFoundError: ``resume=`` or ``safety.checkpoint`` names no file.
        hydra.errors.InstantiationException: a part that ``instantiate`` builds (the envs, ``algo``, ``safety``)
            refused its settings; the refusal (a ``ValueError``) is its cause.
        RunFinished: the resumed run has already trained every epoch asked for.
    """
    settings = plain_settings(OmegaConf.to_container(cfg, resolve=True))
    train = TrainSettings(**OmegaConf.to_container(cfg.train))
    require_int("threads", cfg.threads)
    require_seed("seed", cfg.seed)  # before the env seeds derived from it (seed + 1, ...) can overflow
    require_flag("progress", cfg.progress)
    update_threads = resolve_update_threads(cfg.update_threads, context.launcher if context is not None else None)
    device = resolve_device(cfg.device)
    if cfg.collector.kind not in COLLECTORS:
        raise ValueError(f"unknown collector {cfg.collector.kind!r}; allowed: {', '.join(map(repr, COLLECTORS))}")
    require_int("collector.workers", cfg.collector.workers)
    if cfg.collector.kind != "sync" and train.stagger and cfg.env.get("num_envs", 1) > 1:
        print(f"warning: train.stagger=true is ignored by collector={cfg.collector.kind} (TorchRL's collectors start "
              "every env together); train.stagger=false says so", file=sys.stderr)
    wandb_mode = check_logger(cfg.logger.kind, cfg.logger.mode)
    resume = Path(cfg.resume) if cfg.resume is not None else None
    if resume is not None and unstarted(resume):
        print(f"warning: resume={cfg.resume} stopped before its first checkpoint: starting it from scratch",
              file=sys.stderr)
        checkpoint = None
    else:
        checkpoint = read_checkpoint(resume) if resume is not None else None
    holds_run = any((run_dir / name).exists() for name in (SETTINGS_FILE, METRICS_FILE, "checkpoints"))
    own = checkpoint is not None and run_dir.resolve() in checkpoint.directory.resolve().parents
    stale = holds_run and unstarted(run_dir)  # a run killed before its first checkpoint: this one replaces it
    if holds_run and not own and not stale:
        raise ValueError(f"run directory {str(run_dir)!r} already holds a run; resume={str(run_dir)} continues it, "
                         "or choose another hydra.run.dir")
    if stale and (resume is None or resume.resolve() != run_dir.resolve()):
        print(f"warning: run directory {str(run_dir)!r} holds a run that stopped before its first checkpoint: this "
              "run replaces it", file=sys.stderr)
    if checkpoint is not None:
        check_resume(checkpoint, settings, train.epochs)
    env = instantiate(cfg.env, device=device)
    train.check_eval_env(cfg.collector.kind)
    eval_env = instantiate(cfg.env, device=device, num_envs=train.eval_envs, seed=cfg.seed + 1)
    algo = instantiate(cfg.algo)
    check_learner(algo, cfg.loss.kind)
    build_safety = instantiate(cfg.safety)  # validates the pre-training settings
    # a layer without pre-training validates model, solver, iterations, hidden (and loads safety.checkpoint)
    safety, _ = build_safety(env, checkpoint=None if checkpoint else cfg.safety.get("checkpoint"),
                             pretrain=PretrainSettings(epochs=0), save_to=None, progress=False)
    max_steps = getattr(env, "max_steps", None)  # the episode length, where the env publishes one
    if isinstance(max_steps, int) and -(-train.eval_steps // train.eval_envs) < max_steps:
        print(f"warning: train.eval_steps={train.eval_steps} over train.eval_envs={train.eval_envs} is "
              f"{-(-train.eval_steps // train.eval_envs)} steps per env, fewer than an episode "
              f"(env.max_steps={max_steps}): evaluations whose episodes do not end report no eval reward",
              file=sys.stderr)
    return Plan(train, env, eval_env, algo, build_safety, safety if checkpoint else None, checkpoint,
                run_info(cfg, settings, checkpoint, context), wandb_mode, update_threads, replaces=stale)


def train(cfg: DictConfig, run_dir: Path, name: str | None = None, context: RunContext | None = None
          ) -> tuple[dict, Trainer]:
    """Check every part of the composed config, then run the protocol; return the last eval and the trainer.

    Args:
        cfg: the composed config (``conf/config.yaml`` and its groups).
        run_dir: the run folder (made if absent; one that holds another run is refused).
        name: the logger's run name (default: the run's, ``env__setting__algo[__protocol]__seed``).
        context: what the Hydra run knows beyond ``cfg`` (:class:`RunContext`).

    Returns:
        ``(final, trainer)``: the last evaluation's metrics (``{"eval/...": value}``, as
            :meth:`~safe_marl.training.Trainer.run` returns them; empty where no evaluation ran) and the
            :class:`~safe_marl.training.Trainer` that ran.

    Raises:
        ValueError, FileNotFoundError, PermissionError: a bad setting or resume checkpoint, before anything is
            written (a part that Hydra's ``instantiate`` builds raises it as the cause of an
            ``InstantiationException``: :func:`prepare`).
        RunFinished: the resumed run has trained every epoch asked for.
        safe_marl.diskio.WriteFailed: the disk refused a write of the run (full, over quota, failing).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from hydra import compose, initialize_config_dir
        >>> import safe_marl
        >>> from safe_marl.run import train
        >>> conf = Path(safe_marl.__file__).resolve().parents[1] / "conf"
        >>> tiny = ["train.epochs=1", "train.steps_per_epoch=200", "train.eval_steps=50", "train.eval_envs=2",
        ...         "env.num_envs=4", "env.max_steps=25", "algo.start_steps=50", "algo.update_after=60",
        ...         "algo.batch_size=16", "logger=none", "progress=false"]
        >>> with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        ...     cfg = compose("config", overrides=["safety=none", *tiny])
        >>> final, trainer = train(cfg, Path(tempfile.mkdtemp()) / "run")
        >>> sorted(k for k in final if k.startswith("eval/episode_reward"))
        ['eval/episode_reward/agent_0', 'eval/episode_reward/agent_1']
    """
    plan = prepare(cfg, run_dir, context)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(int(cfg.threads))
    name = name or plan.info["name"]
    if plan.replaces:
        remove_run_files(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    remove_partial_writes(run_dir)
    write_json_atomic(run_dir / SETTINGS_FILE, plan.info)
    if plan.checkpoint is None:
        safety, pretrain_log = plan.build_safety(plan.env, save_to=run_dir / "safety_model.pt", progress=cfg.progress)
        history = None
    else:  # the checkpoint carries the safety model and the metrics so far
        safety, pretrain_log, history = plan.safety, None, plan.checkpoint.metrics_file
    agents = build_learner(plan.env, plan.algo, cfg.loss.kind)
    logger = make_run_logger(cfg.logger.kind, run_dir, plan.info, cfg.logger.project, plan.wandb_mode, name=name)
    sink = MetricsSink(run_dir, logger, history=history)
    trainer = Trainer(plan.env, plan.eval_env, agents, safety, plan.settings, run_dir, sink, seed=cfg.seed,
                      collector=cfg.collector.kind, workers=cfg.collector.workers, progress=cfg.progress,
                      update_threads=plan.update_threads)
    if pretrain_log is not None:
        trainer.log_pretraining(pretrain_log)
        write_json_atomic(run_dir / PRETRAIN_FILE, asdict(pretrain_log.exposure))
    try:
        final = trainer.run(resume=plan.checkpoint.directory if plan.checkpoint else None)
    finally:
        sink.close()
    return final, trainer
