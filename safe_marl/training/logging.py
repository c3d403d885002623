"""Metric sinks: a TorchRL logger of choice plus the machine-readable metrics file every run writes."""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

from torchrl.record.loggers import CSVLogger, Logger

LOGGERS = ("wandb", "csv", "tensorboard", "none")
WANDB_MODES = ("online", "offline", "disabled")
METRICS_FILE = "metrics.jsonl"


def make_logger(
    kind: str,
    run_dir: str | os.PathLike,
    run_name: str,
    project: str = "safe_marl",
    group: str | None = None,
    mode: str | None = None,
) -> Logger | None:
    """A TorchRL logger writing under ``run_dir``.

    Args:
        kind: ``"wandb"``, ``"csv"``, ``"tensorboard"`` or ``"none"``.
        run_dir: the run's directory.
        run_name: the run's name (``env__safety__algo__seed``).
        project, group: wandb project and group (the experiment).
        mode: wandb mode; ``None`` is ``online`` when ``WANDB_API_KEY`` is set, else ``offline`` (no network).
    """
    mode = check_logger(kind, mode)
    run_dir = Path(run_dir)
    if kind == "none":
        return None
    if kind == "csv":
        return CSVLogger(exp_name=run_name, log_dir=str(run_dir / "csv"))
    if kind == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name=run_name, log_dir=str(run_dir / "tensorboard"))
    import wandb
    from torchrl.record.loggers import WandbLogger

    # TorchRL's WandbLogger(offline=True) sets WANDB_MODE=dryrun for the whole process; a later job of a sweep in
    # the same process (sequential or joblib launcher) would read it back. Put the variable back as it was.
    before = os.environ.get("WANDB_MODE")
    try:
        # quiet: no ~30-line run summary after every run; console="off": no capture of the progress bar's output
        return WandbLogger(exp_name=run_name, offline=mode == "offline", save_dir=str(run_dir), project=project,
                           group=group, mode=mode, settings=wandb.Settings(quiet=True, console="off"))
    finally:
        if before is None:
            os.environ.pop("WANDB_MODE", None)
        else:
            os.environ["WANDB_MODE"] = before


def check_logger(kind: str, mode: str | None = None) -> str | None:
    """Validate a logger choice without creating anything; return the wandb mode it will use (else ``None``).

    The wandb mode is ``mode``, else ``WANDB_MODE``, else ``online`` with ``WANDB_API_KEY`` and ``offline``
    without; ``dryrun`` (wandb's old name, which TorchRL writes) means ``offline``.
    """
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; allowed: {', '.join(map(repr, LOGGERS))}")
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ValueError("logger=tensorboard needs the tensorboard package: pip install tensorboard") from None
    if kind != "wandb":
        return None
    mode = mode or os.environ.get("WANDB_MODE") or ("online" if os.environ.get("WANDB_API_KEY") else "offline")
    mode = {"dryrun": "offline"}.get(mode, mode)
    if mode not in WANDB_MODES:
        raise ValueError(f"unknown logger.mode {mode!r}; allowed: {', '.join(map(repr, WANDB_MODES))}")
    return mode


class MetricsSink:
    """Writes every metric to ``run_dir/metrics.jsonl`` (one JSON object per log call) and to a TorchRL logger.

    Each line is ``{"step": frames, "epoch": e, "<name>": value, ...}``; ``scripts/report.py`` reads these files.

    Args:
        run_dir: the run's directory.
        logger: a TorchRL logger that gets every scalar too, or ``None``.
        append: keep the records already in the file and add to them.
        history: a metrics file (a checkpoint's) that becomes the file's content first; it replaces the old file
            in one atomic rename, so an interrupted start never leaves a truncated file.
    """

    def __init__(self, run_dir: str | os.PathLike, logger: Logger | None = None, append: bool = False,
                 history: str | os.PathLike | None = None):
        self.path = Path(run_dir) / METRICS_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.logger = logger
        if history is not None:
            tmp = self.path.with_name(self.path.name + ".tmp")
            shutil.copyfile(history, tmp)
            os.replace(tmp, self.path)
            append = True
        self._file = open(self.path, "a" if append else "w", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def log(self, metrics: dict[str, float], step: int, epoch: int) -> None:
        clean = {k: float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}
        self._file.write(json.dumps({"step": int(step), "epoch": int(epoch), **clean}) + "\n")
        self._file.flush()
        if self.logger is not None:
            for name, value in clean.items():
                self.logger.log_scalar(name, value, step=int(step))

    def flush(self) -> None:
        self._file.flush()

    def restore(self, records_file: str | os.PathLike) -> None:
        """Start with the records of an earlier run (a resumed run keeps the whole history in its file)."""
        with open(records_file, encoding="utf-8") as f:
            self._file.write(f.read())
        self._file.flush()

    def close(self) -> None:
        self._file.close()
        experiment = getattr(self.logger, "experiment", None)
        if experiment is not None and hasattr(experiment, "finish"):
            experiment.finish()


def read_metrics(run_dir: str | os.PathLike) -> list[dict]:
    """The records of a run's metrics file, in order."""
    path = Path(run_dir) / METRICS_FILE
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
