"""The tuning page of the fair Lagrangian baseline (issue 32): the horizon probe, the grid, the selection rule and
the frozen winner, from run folders of ``baselines_probe`` and ``baselines_grid``. Reads only JSON."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safe_marl.diskio import write_text_atomic  # noqa: E402
from safe_marl.report.baselines import eval_reward, save_figure_file  # noqa: E402
from safe_marl.report.fair_baselines import (LATE, ROLLING, SELECTION_RULE, GridCell,  # noqa: E402
                                             cost_limit, cost_series, grid_cells, horizon,
                                             late_cost, learner_name, multiplier_setting, nanmean,
                                             rolling_mean, select, stays_under, study_horizon)
from safe_marl.report.runs import Run, used_runs_lines  # noqa: E402
from safe_marl.report.walltime import load_line  # noqa: E402

# What the shared base learner sets, as the page lists it (read from a run's recorded settings).
SHARED = (("algo.noise_std", "exploration noise"), ("algo.start_steps", "uniform random warm-up steps"),
          ("algo.utd_ratio", "updates per transition"), ("algo.batch_size", "batch"),
          ("algo.cost", "the Lagrangian's cost"), ("algo.failure_cost", "charge per hard failure"),
          ("algo.cost_loss_function", "cost critic's loss"),
          ("algo.lambda_normalise", "actor objective / (1 + lambda)"),
          ("algo.lambda_every", "lambda steps every (transitions)"),
          ("algo.lambda_window", "on the last (episodes)"),
          ("algo.lambda_warmup", "lambda frozen for (transitions)"), ("algo.cost_limit", "d"))


def _setting(run: Run, dotted: str):
    node = run.info.get("config") or {}
    for key in dotted.split("."):
        node = node.get(key) if isinstance(node, dict) else None
    return node


def _num(x: float, digits: str = ".3g") -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:{digits}}"


def protocol_table(run: Run) -> list[str]:
    lines = ["| setting | | value |", "|---|---|---|"]
    lines += [f"| `{key}` | {what} | {_setting(run, key)} |" for key, what in SHARED]
    lines.append(f"| horizon | transitions | {horizon(run):,} |")
    return lines


def probe_table(probe: list[Run]) -> list[str]:
    lines = ["| learner | seed | transitions | stays at or under d for 60k from step | ... to the end from step | "
             "late episode cost per agent | hard failures | final lambda per agent | last evaluation's return |",
             "|---|---|---|---|---|---|---|---|---|"]
    for run in sorted(probe, key=lambda r: (learner_name(r), r.seed)):
        lam = [run.final(f"train/lambda/agent_{i}") for i in range(run.agents)]
        lines.append(f"| {learner_name(run)} | {run.seed} | {horizon(run):,} | {_num(stays_under(run), ',.0f')} | "
                     f"{_num(stays_under(run, None), ',.0f')} | "
                     f"{', '.join(_num(c) for c in late_cost(run))} | {run.final('train/failures'):.0f} | "
                     f"{', '.join(_num(v) for v in lam)} | {_num(eval_reward(run))} |")
    return lines


def grid_table(cells: dict[str, list[GridCell]], winners: dict[str, GridCell]) -> list[str]:
    lines = ["| learner | lambda_lr | lambda_kp | late episode cost per seed (worst agent) | seeds at or under d | "
             "qualifies | mean return | chosen |", "|---|---|---|---|---|---|---|---|"]
    for learner, row in cells.items():
        for c in row:
            late = ", ".join(f"{r.seed}: {v:.3g}" for r, v in zip(c.runs, c.late))
            lines.append(f"| {learner} | {c.lr:g} | {c.kp:g} | {late} | {c.seeds_meeting} of {len(c.runs)} | "
                         f"{'yes' if c.qualifies else 'no'} | {_num(c.mean_return)} | "
                         f"{'**chosen**' if winners[learner] is c else ''} |")
    return lines


def draw_probe(probe: list[Run], path: Path) -> Path:
    """The probe's rolling mean episode cost (worst agent) against d, and lambda (mean over agents)."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8.5, 7.0), sharex=True)
    for run in sorted(probe, key=lambda r: (learner_name(r), r.seed)):
        steps, costs = cost_series(run)
        worst = np.nanmax(np.stack([rolling_mean(row, ROLLING) for row in costs]), axis=0)
        label = f"{learner_name(run)}, seed {run.seed}"
        (line,) = top.plot(steps, worst, label=label)
        lam = nanmean(np.stack([run.series(f"train/lambda/agent_{i}")[1] for i in range(run.agents)]), axis=0)
        bottom.plot(run.series("train/lambda/agent_0")[0], lam, color=line.get_color(), label=label)
    d = cost_limit(probe[0])
    top.axhline(d, color="black", linestyle="--", linewidth=1, label=f"d = {d:g}")
    top.set_yscale("symlog", linthresh=1)
    top.set_ylabel(f"episode cost, rolling mean of {ROLLING} records\n(worst agent)")
    bottom.set_ylabel("lambda (mean over agents)")
    bottom.set_xlabel("training transitions")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    top.legend(fontsize=7)
    return save_figure_file(fig, path)


def draw_grid(cells: dict[str, list[GridCell]], path: Path) -> Path:
    """Late episode cost (worst agent) against lambda_lr, one point per tuning seed, a line per lambda_kp."""
    fig, axes = plt.subplots(1, len(cells), figsize=(6.0 * len(cells), 4.4), squeeze=False)
    for ax, (learner, row) in zip(axes[0], cells.items()):
        for kp in sorted({c.kp for c in row}):
            chosen = sorted((c for c in row if c.kp == kp), key=lambda c: c.lr)
            (line,) = ax.plot([c.lr for c in chosen], [c.mean_late for c in chosen], marker="o",
                              label=f"lambda_kp = {kp:g} (mean over seeds)")
            for c in chosen:
                ax.scatter([c.lr] * len(c.late), c.late, color=line.get_color(), s=12, alpha=0.5)
        d = cost_limit(row[0].runs[0])
        ax.axhline(d, color="black", linestyle="--", linewidth=1, label=f"d = {d:g}")
        ax.set_xscale("log")
        ax.set_yscale("symlog", linthresh=1)
        ax.set_xlabel("lambda_lr")
        ax.set_ylabel(f"late episode cost (last {LATE:.0%} of training, worst agent)")
        ax.set_title(learner)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure_file(fig, path)


def write_tuning_report(path: Path, probe: list[Run], grid: list[Run], left_out: list[str], command: str,
                        notes: str = "") -> Path:
    """Write ``path`` (markdown) and its figures under ``<path's folder>/figures/``.

    Args:
        probe: the horizon probe's runs (study ``baselines_probe``); may be empty.
        grid: the tuning grid's runs (study ``baselines_grid``); may be empty.
    """
    figures = path.parent / "figures"
    rel = lambda p: p.relative_to(path.parent).as_posix()  # noqa: E731
    lines = ["# Tuning the Lagrangian baseline: horizon probe and grid", "", f"Regenerate this page: `{command}`", ""]
    if notes:
        lines += [notes, ""]
    any_run = (probe or grid)[0]
    lines += ["## The shared base learner", "",
              "Every method of the study (Unsafe, the safety layers, the Lagrangian learners) trains on these "
              "settings (`+base_learner=shared`, `conf/base_learner/shared.yaml`; the thesis's own protocol is "
              "unchanged). As recorded by the runs here:", "", *protocol_table(any_run), ""]
    if probe:
        chosen, why = study_horizon(probe)
        lines += ["## Horizon probe", "",
                  f"Both Lagrangian learners, {probe[0].agents} agents, {len({r.seed for r in probe})} tuning seeds "
                  "each, "
                  f"{horizon(probe[0]):,} transitions (10x the thesis's), lambda_lr "
                  f"{multiplier_setting(probe[0])[0]:g}, lambda_kp {multiplier_setting(probe[0])[1]:g}. \"Late\" is "
                  f"the last {LATE:.0%} of the training records; \"stays at or under d\" is the first logged step "
                  f"from which every agent's rolling mean episode cost (over {ROLLING} records of 1000 transitions) "
                  "stays at or under d for 60k transitions (the thesis's horizon), or to the end of the run.", "",
                  *probe_table(probe), "",
                  f"**The study's horizon: {chosen:,} transitions** ({chosen // 60_000}x the thesis's): {why}.", "",
                  f"![probe]({rel(draw_probe(probe, figures / 'baselines_probe.png'))})", ""]
    lines += ["## Selection rule", "", "Written before the study ran, and applied by the code that writes this page "
              "(`safe_marl.report.fair_baselines.select`), per learner:", "", f"> {SELECTION_RULE}", "",
              f"The tuning seeds ({', '.join(str(s) for s in sorted({r.seed for r in probe + grid}))}) are never "
              "reported; the study runs seeds 0-4.", ""]
    if grid:
        cells = grid_cells(grid)
        seeds = sorted({r.seed for r in grid})
        picks = {learner: select(row) for learner, row in cells.items()}
        winners = {learner: pick for learner, (pick, _) in picks.items()}
        lines += ["## Grid", "",
                  f"{len(grid)} runs: {', '.join(cells)} at d = {cost_limit(grid[0]):g}, {grid[0].agents} agents, "
                  f"{horizon(grid[0]):,} transitions, lambda_lr x lambda_kp on tuning seeds "
                  f"{', '.join(map(str, seeds))}.", "",
                  *grid_table(cells, winners), "",
                  f"![grid]({rel(draw_grid(cells, figures / 'baselines_grid.png'))})", "",
                  "## The frozen winner", "",
                  "Transferred unchanged to 4 agents and to d = 1 in the study:", ""]
        lines += [f"- **{learner}**: lambda_lr = {pick.lr:g}, lambda_kp = {pick.kp:g} ({why})."
                  for learner, (pick, why) in picks.items()]
        lines += [""]
    every = [*probe, *grid]
    lines += [load_line(every), "", "## Runs used", "", *used_runs_lines(every, left_out), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, "\n".join(lines), "the tuning page")
    return path
