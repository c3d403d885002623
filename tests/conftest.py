"""Test-wide settings: conf/'s schemas registered, no network, one thread, quiet loggers, and Hypothesis examples fixed per test (the same
cases on every run and every xdist worker; ``HYPOTHESIS_PROFILE=explore`` draws fresh ones)."""

import os

import pytest
import torch
from hypothesis import settings

import safe_marl.structured_configs  # noqa: F401 - registers conf/'s schemas before any test composes conf/

settings.register_profile("suite", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False, database=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "suite"))

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("WANDB_SILENT", "true")


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    yield
