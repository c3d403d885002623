"""Metric sinks: a TorchRL logger of choice plus the machine-readable metrics file every run writes."""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import string
from pathlib import Path

from torchrl.record.loggers import CSVLogger, Logger

from safe_marl.diskio import LineFile, copy_atomic, guarded
from safe_marl.training.records import flatten, protocol_variant

LOGGERS = ("wandb", "csv", "tensorboard", "none")
WANDB_MODES = ("online", "offline", "disabled")
METRICS_FILE = "metrics.jsonl"
WANDB_FLUSH_SECONDS = 1.0  # the longest a logged record waits before it reaches the offline run's .wandb file


def make_logger(
    kind: str,
    run_dir: str | os.PathLike,
    run_name: str,
    project: str = "safe_marl",
    group: str | None = None,
    mode: str | None = None,
    hparams: dict | None = None,
    tags: tuple[str, ...] = (),
    run_id: str | None = None,
) -> Logger | None:
    """A TorchRL logger writing under ``run_dir``, with the run's settings logged as its hyperparameters.

    Args:
        kind: ``"wandb"``, ``"csv"``, ``"tensorboard"`` or ``"none"``.
        run_dir: the run's directory.
        run_name: the run's name (``env__setting__algo[__protocol]__seed``).
        project, group: wandb project and group (the experiment).
        mode: wandb mode; ``None`` is ``online`` when ``WANDB_API_KEY`` is set, else ``offline`` (no network).
        hparams: the run's settings (:func:`run_hparams`): wandb's config (nested), csv's ``hparams`` text and
            tensorboard's hparams (flattened to ``a.b.c`` keys).
        tags: wandb tags.
        run_id: the wandb run id; the same id continues the same wandb run (``resume="allow"``).

    Returns:
        TorchRL's ``CSVLogger`` (under ``run_dir/csv``), ``TensorboardLogger`` (``run_dir/tensorboard``) or
            ``WandbLogger`` (``run_dir/wandb``), or ``None`` for ``"none"``.

    Raises:
        ValueError: an unknown ``kind`` or wandb ``mode``, or ``"tensorboard"`` without the tensorboard package
            (:func:`check_logger`).
    """
    mode = check_logger(kind, mode)
    run_dir = Path(run_dir)
    if kind == "none":
        return None
    if kind == "csv":
        logger = CSVLogger(exp_name=run_name, log_dir=str(run_dir / "csv"))
        if hparams:
            logger.log_hparams(flatten(hparams))
        return logger
    if kind == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        logger = TensorboardLogger(exp_name=run_name, log_dir=str(run_dir / "tensorboard"))
        if hparams:  # add_hparams takes scalars and strings only
            logger.log_hparams({k: v if isinstance(v, (bool, int, float, str)) else json.dumps(v)
                                for k, v in flatten(hparams).items()})
        return logger
    import wandb
    from torchrl.record.loggers import WandbLogger

    # TorchRL's WandbLogger(offline=True) sets WANDB_MODE=dryrun for the whole process; a later job of a sweep in
    # the same process (sequential or joblib launcher) would read it back. Put the variable back as it was.
    before = os.environ.get("WANDB_MODE")
    # silent: no wandb lines on the console (no run summary, no "offline" banner); console="off": no capture of
    # the progress bar's output. wandb-core writes the run's .wandb file only every x_transaction_log_flush_interval
    # seconds (15 by default) and dies with a killed process, so a kill -9 lost every record of the last 15 s:
    # flush every second.
    settings = wandb.Settings(silent=True, console="off", x_transaction_log_flush_interval=WANDB_FLUSH_SECONDS)
    run_dir.mkdir(parents=True, exist_ok=True)  # wandb warns about a missing git root otherwise
    try:
        return WandbLogger(exp_name=run_name, offline=mode == "offline", save_dir=str(run_dir), id=run_id,
                           project=project, group=group, mode=mode, config=hparams, tags=list(tags) or None,
                           settings=settings, log_env_packages=False)  # its "env" key would replace ours
    finally:
        if before is None:
            os.environ.pop("WANDB_MODE", None)
        else:
            os.environ["WANDB_MODE"] = before


def make_run_logger(kind: str, run_dir: str | os.PathLike, info: dict, project: str = "safe_marl",
                    mode: str | None = None, name: str | None = None) -> Logger | None:
    """:func:`make_logger` for a run from its ``run.json`` (``info``): its settings as hyperparameters
    (:func:`run_hparams`), its recorded ``wandb_id`` (a resumed run continues its wandb run), grouped by study and
    protocol variant (``study``, or ``study__code`` for another variant than ``text``), tagged with the protocol,
    setting, algorithm and agent count.

    Args:
        name: the run's name; default ``info["name"]``.
    """
    hparams = run_hparams(info)
    variant, study = hparams["protocol"], info.get("study", "default")
    tags = (f"protocol={variant}", f"setting={info.get('safety')}", f"algo={info.get('algo')}",
            f"agents={info.get('agents')}")
    return make_logger(kind, run_dir, name or info["name"], project, study if variant == "text" else
                       f"{study}__{variant}", mode, hparams=hparams, tags=tags, run_id=run_id(info.get("wandb_id")))


def run_id(recorded: object = None) -> str:
    """``recorded`` (a resumed run's ``wandb_id``) if it is a valid wandb run id, else a fresh one (8 lowercase
    letters and digits, as wandb makes them): the id names the offline run's folder, so nothing else is taken."""
    if isinstance(recorded, str) and re.fullmatch(r"[A-Za-z0-9_-]{1,64}", recorded):
        return recorded
    alphabet = string.ascii_lowercase + string.digits
    return "".join(secrets.choice(alphabet) for _ in range(8))


def run_hparams(info: dict) -> dict:
    """A run's hyperparameters for its logger: every recorded setting (``run.json``'s ``"config"``: ``seed``,
    ``agents``, ``study``, ``env``, ``safety``, ``algo``, ``train``, ...) plus what the report groups runs by:
    ``setting`` (``rsgsm``, ``rgsm-exact-it3``), ``safety_preset``, ``algorithm`` (``iddpg``), ``protocol`` (the
    variant: ``text``, ``code``, ``code-reward_text``), ``protocol_families`` and the ``code`` version."""
    families = info.get("protocol") or {}
    return {**info.get("config", {}), "setting": info.get("safety"), "safety_preset": info.get("safety_preset"),
            "algorithm": info.get("algo"), "protocol": protocol_variant(families),
            "protocol_families": dict(families), "code": info.get("code")}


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
    A line the disk refuses is cut back off (never a torn line) and raises :class:`~safe_marl.diskio.WriteFailed`.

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
            copy_atomic(history, self.path, "the metrics", tmp=self.path.with_name(self.path.name + ".tmp"))
            append = True
        self._file = LineFile(self.path, "the metrics", append=append)

    def log(self, metrics: dict[str, float], step: int, epoch: int) -> None:
        """Write one record: a line of the metrics file, and the same scalars to the logger in one call.

        Args:
            metrics: ``{name: value}``; ``None`` and non-finite values are left out (JSON has no NaN).
            step: the record's ``step`` (the frames so far; the logger's step).
            epoch: the record's ``epoch`` (``-1`` for the pre-training's).

        Raises:
            safe_marl.diskio.WriteFailed: the disk refused the line (it is cut back off), or the logger's write.
        """
        clean = {k: float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}
        self._file.write(json.dumps({"step": int(step), "epoch": int(epoch), **clean}) + "\n")
        if self.logger is not None and clean:
            # one call: one wandb history row per record (each scalar alone made a row of its own)
            with guarded(f"the {type(self.logger).__name__}'s records", self.path.parent):
                self.logger.log_metrics(clean, step=int(step))

    def flush(self) -> None:
        """Nothing to do: every record is on disk when :meth:`log` returns (kept for the sinks' interface)."""

    def restore(self, records_file: str | os.PathLike) -> None:
        """Start with the records of an earlier run (a resumed run keeps the whole history in its file).

        Args:
            records_file: a metrics file (a checkpoint's copy), appended as it is.

        Raises:
            FileNotFoundError: no file at ``records_file``.
            safe_marl.diskio.WriteFailed: the disk refused the write.
        """
        with open(records_file, encoding="utf-8") as f:
            self._file.write(f.read())

    def close(self) -> None:
        """Close the metrics file, and finish the logger's run where it has one (wandb)."""
        self._file.close()
        experiment = getattr(self.logger, "experiment", None)
        if experiment is not None and hasattr(experiment, "finish"):
            experiment.finish()


def read_metrics(run_dir: str | os.PathLike) -> list[dict]:
    """The records of a run's metrics file, in order.

    Args:
        run_dir: the run's directory (or a checkpoint's: it holds a copy of the file).

    Returns:
        One dict per line of ``run_dir/metrics.jsonl``: ``{"step": int, "epoch": int, "<name>": float, ...}``.

    Raises:
        FileNotFoundError: ``run_dir`` has no metrics file.
    """
    path = Path(run_dir) / METRICS_FILE
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
