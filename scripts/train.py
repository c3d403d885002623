"""Train agents in the reach arena behind a safety layer: the thesis protocol by default.

    python scripts/train.py safety=rsgsm agents=2              # pre-train RSGSM, 10 epochs of IDDPG, evaluations
    python scripts/train.py -m safety=none,rasm,rsgsm seed=0,1  # a sweep (add hydra/launcher=joblib for parallel)
    python scripts/train.py resume=outputs/default/<run>        # continue from the run's last checkpoint, with
                                                                # the overrides the run was started with

Every setting is checked (and a resume checkpoint read and compared) before anything is written, so a failed
command leaves an existing run folder exactly as it was. What a run composes lives in :mod:`safe_marl.run`
(importable: ``safe_marl.run.train(cfg, run_dir)``); this script is its Hydra entry point.
"""

import json
import os
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from safe_marl.cli import check_output_dirs, one_line_warnings, user_errors_exit, with_recorded_overrides
from safe_marl.overrides import check_overrides
from safe_marl.run import (RENAMED_FILES, RUN_FILES, Plan, RunContext, RunFinished, check_resume,  # noqa: F401
                           choices, prepare, remove_partial_writes, remove_run_files, resolve_device,
                           resolve_update_threads, run_info, train, unstarted)
from safe_marl.structured_configs import register_configs
from safe_marl.training.checkpoint import SETTINGS_FILE


def writable_run_dir() -> Path:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if not os.access(run_dir, os.W_OK):
        raise PermissionError(f"output directory {str(run_dir)!r} is not writable; set hydra.run.dir=PATH")
    return run_dir


def hydra_context() -> RunContext:
    """What Hydra's run knows beyond the config: group choices, the command line's overrides, a sweep's launcher."""
    hydra_cfg = HydraConfig.get()
    launcher = None
    if hydra_cfg.mode == RunMode.MULTIRUN:
        launcher = {k: OmegaConf.select(hydra_cfg.launcher, k, default=None)
                    for k in ("_target_", "n_jobs", "cpus_per_task")}
    return RunContext(dict(hydra_cfg.runtime.choices), tuple(hydra_cfg.overrides.task), launcher)


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
@user_errors_exit
def main(cfg: DictConfig) -> dict:
    one_line_warnings()
    run_dir = writable_run_dir()
    made_now = not any(run_dir.iterdir())  # Hydra made it for this command
    try:
        final, trainer = train(cfg, run_dir, context=hydra_context())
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
    summary = ", ".join(f"{k.removeprefix('eval/')}={v:.3g}" for k, v in final.items())
    print(f"{name}: {summary}\nrun directory: {run_dir}")
    return final


if __name__ == "__main__":
    register_configs()  # before Hydra composes conf/, which starts from the library's schemas
    check_output_dirs(sys.argv[1:])
    # a crafted run.json is refused in one line here, before Hydra sees any of it
    sys.argv[1:] = user_errors_exit(with_recorded_overrides)(sys.argv[1:], Path(__file__).parents[1] / "conf")
    # an unknown key or group option, or an added or deleted setting: one line, before Hydra makes the run folder
    user_errors_exit(check_overrides)(sys.argv[1:], Path(__file__).parents[1] / "conf")
    main()
