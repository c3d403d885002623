"""Metric sinks: a TorchRL logger of choice plus the machine-readable metrics file every run writes."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from torchrl.record.loggers import CSVLogger, Logger

LOGGERS = ("wandb", "csv", "tensorboard", "none")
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
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; allowed: {', '.join(map(repr, LOGGERS))}")
    run_dir = Path(run_dir)
    if kind == "none":
        return None
    if kind == "csv":
        return CSVLogger(exp_name=run_name, log_dir=str(run_dir / "csv"))
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ValueError("logger=tensorboard needs the tensorboard package: pip install tensorboard") from None
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name=run_name, log_dir=str(run_dir / "tensorboard"))
    from torchrl.record.loggers import WandbLogger

    env_mode = os.environ.get("WANDB_MODE")
    mode = mode or env_mode or ("online" if os.environ.get("WANDB_API_KEY") else "offline")
    allowed = ("online", "offline", "disabled")
    if mode not in allowed:
        raise ValueError(f"unknown logger.mode {mode!r}; allowed: {', '.join(map(repr, allowed))}")
    return WandbLogger(exp_name=run_name, offline=mode == "offline", save_dir=str(run_dir), project=project,
                       group=group, mode=mode)


class MetricsSink:
    """Writes every metric to ``run_dir/metrics.jsonl`` (one JSON object per log call) and to a TorchRL logger.

    Each line is ``{"step": frames, "epoch": e, "<name>": value, ...}``; ``scripts/report.py`` reads these files.
    """

    def __init__(self, run_dir: str | os.PathLike, logger: Logger | None = None, append: bool = False):
        self.path = Path(run_dir) / METRICS_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.logger = logger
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
