"""The fair baseline study's numbers (safe_marl.report.fair_baselines, fair_study) on hand-made runs: the charged
cost, late means, when a cost stays under the limit, the study's horizon, the selection rule and its branches,
and the pages written from them."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from safe_marl.report.baselines_tuning import write_tuning_report
from safe_marl.report.fair_baselines import (GridCell, charged_cost, grid_cells, late_cost, meets, select,
                                             stays_under, study_horizon)
from safe_marl.report.fair_study import Numbers, first_page_claims, label, numbers, write_study_report
from safe_marl.report.runs import Run


def make_run(costs, *, lagrangian=True, centralised=False, d=7.5, lr=0.01, kp=0.0, seed=100, study="baselines_grid",
             failures=None, reward=10.0, safety="none", signal_model=None, path=Path("run"), steps_per_record=1000):
    """A run of 2 agents whose record ``t`` logs episode cost ``costs[t]`` for both agents (indicator ``costs[t]``,
    failure share ``failures[t]``)."""
    failures = failures if failures is not None else [0.0] * len(costs)
    records, total = [], 0.0
    for t, (c, f) in enumerate(zip(costs, failures)):
        total += f
        r = {"step": (t + 1) * steps_per_record, "epoch": 0, "train/updates": t, "train/failures": total,
             "train/deep_violations_cumulative": 0.25 * 2 * (t + 1) * steps_per_record}  # a quarter of agent-steps
        for i in range(2):
            r.update({f"train/episode_cost/agent_{i}": c + d * f, f"train/episode_cost_indicator/agent_{i}": c,
                      f"train/episode_cost_failure/agent_{i}": f, f"train/episode_cost_count/agent_{i}": 2 * c,
                      f"train/lambda/agent_{i}": 1.0 + t})
        records.append(r)
    evaluation = {"step": len(costs) * steps_per_record, "epoch": 0, "eval/violations": 0.0, "eval/failures": 1.0,
                  "eval/episodes": 20.0, "eval_noisy/failures": 2.0, "eval_noisy/episodes": 21.0}
    for prefix in ("eval", "eval_noisy"):
        for i in range(2):
            evaluation.update({f"{prefix}/episode_reward/agent_{i}": reward + i,
                               f"{prefix}/episode_cost_indicator/agent_{i}": 3.0,
                               f"{prefix}/episode_cost_failure/agent_{i}": 0.05})
    records.append(evaluation)
    safety_cfg = {"signal_model": signal_model} if signal_model else {}
    info = {"study": study, "safety": safety, "agents": 2, "seed": seed,
            "config": {"algo": {"lagrangian": lagrangian, "centralised": centralised, "cost_limit": d,
                                "lambda_lr": lr, "lambda_kp": kp},
                       "safety": safety_cfg, "train": {"epochs": 1, "steps_per_epoch": len(costs) * steps_per_record}}}
    return Run(Path(path), info, records)


def test_charged_cost_adds_d_per_failure_and_late_is_the_last_tenth():
    run = make_run([20.0] * 18 + [1.0, 3.0], failures=[0.0] * 19 + [0.5])
    steps, cost = charged_cost(run, 7.5)
    assert cost.shape == (2, 20) and cost[0, -1] == 3.0 + 7.5 * 0.5
    assert late_cost(run).tolist() == [(1.0 + 6.75) / 2] * 2  # the learner's own: the last 2 of 20 records
    assert late_cost(run, 1.0).tolist() == [(1.0 + 3.5) / 2] * 2
    assert meets(run) and not meets(make_run([20.0] * 20))


def test_stays_under_is_the_first_step_of_a_stretch_under_the_limit():
    costs = [30.0] * 10 + [0.0] * 10 + [100.0] + [0.0] * 79
    run = make_run(costs)
    # the first stretch falls under 7.5 at record 17 (two 30s in the window), but the spike at record 20 lifts
    # the rolling mean of 10 records to 10 until it leaves the window: under for good from record 30 (step 31k)
    assert stays_under(run, None) == 31_000.0
    assert stays_under(make_run(costs[:20]), None) == 18_000.0
    # a stretch of 60k transitions: the first one starts at record 30 too; one of 2k already at record 17
    assert stays_under(run) == 31_000.0 and stays_under(run, 2000) == 18_000.0
    assert math.isnan(stays_under(make_run([30.0] * 20), None)) and math.isnan(stays_under(make_run(costs[:50])))


def test_the_study_horizon_is_a_multiple_of_the_thesis_horizon_that_holds_the_probe_s_stretch():
    early = [make_run([30.0] * 10 + [0.0] * 590, seed=s) for s in (100, 101)]
    assert study_horizon(early)[0] == 180_000  # at least 3x the thesis's
    late = early + [make_run([30.0] * 250 + [0.0] * 350, seed=102)]
    chosen, why = study_horizon(late)
    assert chosen == 360_000 and "258,000" in why  # 258k + 60k: 6x 60k
    never = [make_run([30.0] * 600)]
    assert study_horizon(never)[0] == 600_000


def test_selection_takes_the_best_return_among_the_qualified_else_the_lowest_cost():
    def cell(lr, late_costs, reward):
        return GridCell("IDDPG-Lag", lr, 0.0, tuple(make_run([c] * 20, lr=lr, seed=100 + k, reward=reward)
                                                    for k, c in enumerate(late_costs)))
    a, b, c = cell(1e-3, [1.0, 2.0, 30.0], 50.0), cell(1e-2, [1.0, 1.0, 1.0], 40.0), cell(1e-1, [30.0] * 3, 90.0)
    assert a.qualifies and b.qualifies and not c.qualifies and a.seeds_meeting == 2
    winner, why = select([a, b, c])
    assert winner is a and why.startswith("2 of 3 configurations qualify")
    d, e = cell(1e-3, [10.0, 30.0, 30.0], 10.0), cell(1e-2, [9.0, 9.0, 9.0], 5.0)
    winner, why = select([d, e])
    assert winner is e and why.startswith("none of the 2")


def test_grid_cells_group_by_learner_and_multiplier_setting():
    runs = [make_run([1.0] * 10, lr=lr, kp=kp, centralised=central, seed=s)
            for lr in (0.1, 0.001) for kp in (0.0, 1.0) for central in (False, True) for s in (100, 101)]
    cells = grid_cells(runs)
    assert list(cells) == ["IDDPG-Lag", "MADDPG-Lag"]
    assert [(c.lr, c.kp) for c in cells["IDDPG-Lag"]] == [(0.001, 0.0), (0.001, 1.0), (0.1, 0.0), (0.1, 1.0)]
    assert all(len(c.runs) == 2 for c in cells["MADDPG-Lag"])


def test_the_tuning_and_study_pages_are_written_with_their_figures(tmp_path):
    probe = [make_run([30.0] * 50 + [0.0] * 550, study="baselines_probe", seed=s, centralised=c,
                      path=tmp_path / f"p{s}{c}")
             for s in (100, 101) for c in (False, True)]
    grid = [make_run([c] * 20, lr=lr, seed=s, path=tmp_path / f"g{lr}{s}") for lr in (0.01, 0.1) for s, c
            in zip((100, 101, 102), (1.0, 2.0, 9.0))]
    page = write_tuning_report(tmp_path / "out" / "baselines_tuning.md", probe, grid, [], "cmd")
    text = page.read_text()
    assert "**The study's horizon: 180,000 transitions**" in text and "**chosen**" in text
    assert (tmp_path / "out" / "figures" / "baselines_probe.png").is_file()
    assert (tmp_path / "out" / "figures" / "baselines_grid.png").is_file()
    study = [make_run([5.0] * 20, study="baselines_v2", seed=s, path=tmp_path / f"s{s}") for s in range(5)]
    study += [make_run([0.0] * 20, lagrangian=False, safety="joint", signal_model="analytic", study="baselines_v2",
                       seed=s, path=tmp_path / f"j{s}") for s in range(5)]
    assert label(study[0]) == "IDDPG-Lag (d=7.5)" and label(study[-1]) == "Joint, analytic (prior knowledge)"
    absorbing = make_run([5.0] * 20, study="baselines_v2_absorbing", centralised=True, path=tmp_path / "a0")
    absorbing.info["config"]["algo"]["failure_absorbing"] = True
    assert label(absorbing) == "MADDPG-Lag (d=7.5, absorbing)"
    x = numbers(study[0])
    assert x.late[7.5] == 5.0 and x.eval_cost[7.5] == pytest.approx(3.0 + 7.5 * 0.05) and x.pretrain == 0.0
    page = write_study_report(tmp_path / "out" / "baselines.md", study, [], "cmd")
    text = page.read_text()
    assert "Runs whose worst agent's late episode cost is at most d: IDDPG-Lag (d=7.5): 5 of 5" in text
    assert x.deep_share == pytest.approx(0.25) and x.noisy_episodes == 21.0
    assert "deeper than 1e-3 (IQM): IDDPG-Lag (d=7.5): 25%; Joint, analytic (prior knowledge): 25%." in text
    assert "Joint, analytic (prior knowledge): 5 of 5 (late cost 0)" in text  # held to 7.5, though not trained on it
    assert "| 10.5, 3.38, 1 of 20; " in text and "(10.5, 3.38, 2 of 21; " in text  # failed of all eval episodes
    for name in ("cumulative_failures", "episode_cost", "lambda"):
        assert (tmp_path / "out" / "figures" / f"baselines_v2_{name}.png").is_file()
    assert np.isfinite(x.eval_return) and json.dumps(x.late)


def _numbers(failures=0.0, pretrain=0.0, late=0.0, eval_return=10.0, deep=0.0) -> Numbers:
    return Numbers(failures, failures, pretrain, {7.5: late, 1.0: late}, 0.0, 0.0, eval_return, {}, 0.0, 20.0,
                   eval_return, {}, 0.0, 20.0, deep)


def test_the_first_page_s_claims_are_checked_on_the_study_s_numbers():
    table = {(2, "IDDPG-Lag (d=7.5)"): [_numbers(10.0, late=5.0, eval_return=100.0), _numbers(20.0, late=9.0)],
             (2, "IDDPG-Lag (d=7.5, absorbing)"): [_numbers(0.0)],  # post hoc: not the first page's setting
             (2, "Joint, learned (converged)"): [_numbers(0.0, pretrain=300.0, eval_return=5.0)] * 2,
             (4, "IDDPG-Lag (d=7.5)"): [_numbers(100.0, late=20.0)] * 2,
             (4, "MADDPG-Lag (d=7.5)"): [_numbers(300.0, late=20.0)] * 2}
    text = "\n".join(first_page_claims(table))
    assert "2 agents: 2 of 2 Lagrangian runs fail in training (10-20 by 60k, 10-20 in all); **holds**" in text
    assert "2 agents: 1 of 2 Lagrangian runs end with a late cost at most their d; **does not hold**" in text
    assert "4 agents: 0 of 4 Lagrangian runs end with a late cost at most their d; **holds**" in text
    assert "in training 15 against 0, **holds**; with pre-training 15 against 300, **does not hold**" in text
    assert "over IDDPG-Lag's: 3 at d = 7.5; **holds**" in text
    assert ("Joint, learned (converged) fails in training in 0 of 2 runs (0-0), with pre-training in 2 (300-300). "
            "The joint layers without a training failure: **holds**; counting pre-training: **does not hold**") in text
    assert "2 agents (first page: higher): IQM eval return, Lagrangian 55 to 55, layers 5 to 5; **holds**" in text
    # a claim without its settings is not called true: no layers at 4 agents, no analytic layer at all
    assert "4 agents (first page: lower)" not in text
    assert text.endswith("within one percentage point).* Not checked: none of its settings ran.")
