"""Can the Lagrangian learner meet a constraint at all? One agent, box constraints only, a generous limit.

The safe box is shrunk to ``[0.35, 0.65]`` while the target still spawns in ``[0.2, 0.8]``, so the reward pulls the
agent out of the box on most steps: with lambda held at 0 the late episode cost is far above the limit, and the
multiplier has something to do. The learner is the study's (``conf/base_learner/shared.yaml``: the indicator
cost, a failure charged the episode's whole budget, the actor's ``(1 + lambda)`` scaling, lambda on a cadence
over a moving window after a warm-up, an MSE cost critic, a fixed update ratio), shrunk to 32k transitions with
100-step episodes, a shorter warm-up and cadence, a larger lambda step and 0.25 updates per transition.

What was measured with this test's settings (32k transitions, seeds 0-2; a seed "passes" when the three
assertions on the Lagrangian run hold):

- as tested: late episode cost 0.00, 0.00, 0.00 (d = 20), all pass; with lambda held at 0 about 58 on each seed;
- the failure charge off (``algo.failure_cost=0``): 23.3, 0.12, 20.2: seeds 0 and 2 fail, so the charge makes
  the difference for this test's seed;
- the ``(1 + lambda)`` scaling off: 0.28, 0.36, 0.00, all pass: the scaling does not make the difference here;
- both off: 0.00, 10.1, 15.3: seed 2 fails.

Earlier, shorter runs (20k transitions) with a charge of 100, the cost of violating every step for the cost
critic's horizon, stayed above the limit (late cost 33-76), which is why the charge is the budget ``d``.
"""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import safe_marl.run as run
from safe_marl.training import read_metrics

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 20.0
SANITY = ["agents=1", "algo=iddpg_lag", "+base_learner=shared", "logger=none", "progress=false", "update_threads=1",
          "env.safe_box=[0.35,0.65]", "env.max_steps=100", f"algo.cost_limit={LIMIT:g}", "algo.batch_size=128",
          "algo.start_steps=1000", "algo.update_after=1000", "algo.lambda_every=1000", "algo.lambda_window=20",
          "algo.lambda_warmup=2000", "algo.lambda_lr=0.05", "train.steps_per_epoch=4000", "train.eval_steps=1000",
          "train.eval_envs=10", "train.eval_noisy=false", "train.log_every=1000", "algo.utd_ratio=0.25", "seed=0"]


def _train(tmp_path: Path, *overrides: str) -> tuple[list[float], list[float]]:
    """The run's logged mean episode cost and lambda, one value per training record."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*SANITY, *overrides])
    run.train(cfg, tmp_path)
    records = [r for r in read_metrics(tmp_path) if "train/episode_cost/agent_0" in r]
    return [r["train/episode_cost/agent_0"] for r in records], [r["train/lambda/agent_0"] for r in records]


def _late(values: list[float]) -> list[float]:
    return values[-max(1, len(values) // 4):]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_lagrangian_learner_meets_a_generous_box_limit_and_its_multiplier_settles(tmp_path):
    cost, lam = _train(tmp_path / "lagrangian", "train.epochs=8")
    late_cost, late_lam = _late(cost), _late(lam)
    assert sum(late_cost) / len(late_cost) <= LIMIT, (cost, lam)
    # settled: lambda rose while the cost was over the limit, and in the last quarter it no longer grows (dual
    # ascent brings it down while the cost stays under the limit)
    assert max(lam) > 1.0, lam
    assert max(late_lam) <= late_lam[0] + 0.05 * max(lam), lam
    # the control: with lambda held at 0 the same learner stays far above the limit, so the limit binds
    cost, _ = _train(tmp_path / "unconstrained", "train.epochs=3", "algo.lambda_lr=0")
    assert sum(_late(cost)) / len(_late(cost)) > 2 * LIMIT, cost
