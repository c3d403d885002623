"""Training: the protocol loop, evaluation, metrics sinks and checkpoints."""

from safe_marl.training.logging import LOGGERS, MetricsSink, make_logger, read_metrics
from safe_marl.training.settings import TrainSettings
from safe_marl.training.trainer import COLLECTORS, Trainer

__all__ = ["COLLECTORS", "LOGGERS", "MetricsSink", "TrainSettings", "Trainer", "make_logger", "read_metrics"]
