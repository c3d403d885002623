"""The package's layers (pyproject.toml's import-linter contract): every import points down the house, so no
circle can grow back (safety's pre-training once imported the step path from training, which imports safety)."""

from pathlib import Path

from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[1]


def test_imports_follow_the_layers():
    assert lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True) == 0


def test_the_step_path_sits_below_safety_and_training():
    import safe_marl.safety.pretrain as pretrain
    import safe_marl.stepping as stepping
    import safe_marl.training.loop as loop

    assert pretrain.StepPath is stepping.StepPath is loop.StepPath
