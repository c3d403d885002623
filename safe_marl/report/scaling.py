"""The N-agent study (issue 10): safety, reward and cost per step of every safety layer against the agent count.

Reads only JSON (``run.json``, ``metrics.jsonl``, ``timing.json``): building a report never runs code.
"""

from __future__ import annotations

import json
import math
import shlex
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safe_marl.diskio import save_figure, write_text_atomic  # noqa: E402
from safe_marl.report.claims import deep_violation_share  # noqa: E402
from safe_marl.report.figures import label  # noqa: E402
from safe_marl.report.markdown import fmt, mean_of, pct  # noqa: E402
from safe_marl.report.runs import Run, group  # noqa: E402
from safe_marl.report.walltime import load_line, read_timing  # noqa: E402
from safe_marl.training.records import flatten  # noqa: E402
from safe_marl.training.settings import VIOLATION_DEPTH  # noqa: E402

MARKERS = ["o", "s", "^", "D", "v", "P", "X", "*"]  # lines that coincide (several layers at 0 failures) stay apart
# Table and legend order: the sweep's layers first (conf/experiment/scaling.yaml), any other setting after them.
SETTING_ORDER = ("none", "rasm", "rsgsm", "rgsm", "joint", "joint_analytic")
# The swept keys of a scaling sweep; every other override is the same for all runs of one sweep.
SWEPT = ("agents", "safety", "seed")
# The settings that make up the protocol (conf/config.yaml, conf/algo, conf/env); the report states their values.
PROTOCOL_KEYS = ("env.backend", "env.num_envs", "env.max_steps", "train.epochs", "train.steps_per_epoch",
                 "train.eval_steps", "train.eval_envs", "algo.start_steps", "algo.update_after",
                 "algo.updates_per_episode", "algo.batch_size", "algo.centralised")
# Pre-training matters only for runs with a learned signal model.
PRETRAIN_KEYS = ("safety.pretrain.epochs", "safety.pretrain.steps_per_epoch", "safety.pretrain.num_envs")


@dataclass(frozen=True)
class ScalingRow:
    """One (agents, setting) cell of the study, over its seeds.

    Args:
        agents: number of agents N.
        setting: the run's safety setting (``run.json``'s ``safety``, e.g. ``joint_analytic``, ``rasm-analytic``).
        seeds: the seeds, ascending.
        failures: hard failures (episodes ended by a failure) per run, one per seed.
        deep_share: mean over seeds of the share of training agent-steps with a signal above ``VIOLATION_DEPTH``.
        depth_max: the deepest signal of any training agent-step of any seed.
        infeasible_share: mean over seeds of the share of agent-steps whose correction was infeasible
            (NaN without a safety layer).
        eval_reward: the last evaluation's episode reward, mean over agents and seeds (NaN if no episode ended).
        ms_per_step: wall time of training (``timing.json``'s ``total``) per batched env step, mean over seeds.
        collection_ms_per_step: of which collection (policy, safety layer, env), per batched env step.
        ms_per_update: learner time per update (all agents), mean over seeds.
    """

    agents: int
    setting: str
    seeds: tuple[int, ...]
    failures: tuple[float, ...]
    deep_share: float
    depth_max: float
    infeasible_share: float
    eval_reward: float
    ms_per_step: float
    collection_ms_per_step: float
    ms_per_update: float


def _per(timing: dict | None, seconds: str, count: str) -> float:
    if timing is None or not timing.get(count):
        return math.nan
    return 1000.0 * float(timing[seconds]) / float(timing[count])


def infeasible_share(run: Run) -> float:
    """Share of training agent-steps whose correction was infeasible (NaN without a safety layer)."""
    steps = run.final("train/frames") if not math.isnan(run.final("train/frames")) else run.final_step()
    return run.final("safety/infeasible") / max(steps * run.agents, 1)


def mean_eval_reward(run: Run) -> float:
    """The last evaluation's episode reward, mean over agents (NaN if no evaluation episode ended)."""
    return mean_of([run.final(f"eval/episode_reward/agent_{i}") for i in range(run.agents)])


def setting_key(setting: str) -> tuple[int, str]:
    """Sort key: :data:`SETTING_ORDER` first, then by name."""
    return (SETTING_ORDER.index(setting), "") if setting in SETTING_ORDER else (len(SETTING_ORDER), setting)


def scaling_rows(runs: list[Run]) -> list[ScalingRow]:
    """One row per (agents, setting), ordered by setting (:data:`SETTING_ORDER`) then agent count."""
    rows = []
    for (agents, setting), cell in group(runs).items():
        timings = [read_timing(r) for r in cell]
        rows.append(ScalingRow(
            agents=agents, setting=setting, seeds=tuple(r.seed for r in cell),
            failures=tuple(r.final("train/failures") for r in cell),
            deep_share=mean_of([deep_violation_share(r) for r in cell]),
            depth_max=max((r.final("train/violation_depth_max") for r in cell), default=math.nan),
            infeasible_share=mean_of([infeasible_share(r) for r in cell]),
            eval_reward=mean_of([mean_eval_reward(r) for r in cell]),
            ms_per_step=mean_of([_per(t, "total", "iterations") for t in timings]),
            collection_ms_per_step=mean_of([_per(t, "collection", "iterations") for t in timings]),
            ms_per_update=mean_of([_per(t, "updates", "updates_run") for t in timings])))
    return sorted(rows, key=lambda row: (setting_key(row.setting), row.agents))


def _natural(value: str) -> tuple[int, float, str]:
    try:
        return (0, float(value), "")
    except ValueError:
        return (1, 0.0, value)


def sweep_commands(runs: list[Run], script: str = "scripts/train.py") -> list[tuple[str, int, int]]:
    """The ``-m`` commands that make these runs, from each run's recorded overrides.

    Runs whose overrides outside :data:`SWEPT` agree form one sweep; its swept values are those of its runs.

    Returns:
        ``(command, runs present, runs the command makes)`` per sweep (fewer present: a run missing or failed).
    """
    sweeps: dict[tuple[str, ...], list[Run]] = {}
    for run in runs:
        fixed = tuple(o for o in run.info.get("overrides", []) if o.split("=", 1)[0].lstrip("+~") not in SWEPT)
        sweeps.setdefault(fixed, []).append(run)
    out = []
    for fixed, members in sweeps.items():
        values = {"agents": {str(r.agents) for r in members}, "seed": {str(r.seed) for r in members},
                  "safety": {str(r.info.get("safety_preset", r.setting)) for r in members}}
        swept = [f"agents={','.join(sorted(values['agents'], key=_natural))}",
                 f"safety={','.join(sorted(values['safety'], key=setting_key))}",
                 f"seed={','.join(sorted(values['seed'], key=_natural))}"]
        head = [o for o in fixed if o.startswith("+experiment=")]
        rest = [o for o in fixed if o not in head]
        words = ["python", script, "-m", *head, *swept, *rest]
        made = math.prod(len(v) for v in values.values())
        present = len({(r.agents, r.info.get("safety_preset", r.setting), r.seed) for r in members})
        out.append((" ".join(shlex.quote(w) for w in words), present, made))
    return out


def _values(runs: list[Run], key: str) -> str:
    shown = lambda v: v if isinstance(v, str) else json.dumps(v)  # noqa: E731 - torch, not "torch"; null, true
    counts = Counter(shown(flatten(r.info.get("config", {})).get(key)) for r in runs)
    if len(counts) == 1:
        return f"`{key}={next(iter(counts))}`"
    return f"`{key}`: " + ", ".join(f"{v} ({n} runs)" for v, n in sorted(counts.items()))


def protocol_lines(runs: list[Run]) -> list[str]:
    """Markdown bullets: the protocol settings, seeds, protocol families and code versions of ``runs``.

    A setting that differs between runs lists each value with its number of runs.
    """
    seeds = Counter(len(cell) for cell in group(runs).values())
    all_seeds = sorted({r.seed for r in runs})
    lines = [f"- Runs: {len(runs)}; seeds per (agents, setting): "
             + ", ".join(f"{k} ({n} cells)" for k, n in sorted(seeds.items()))
             + f"; seeds used: {', '.join(map(str, all_seeds))}.",
             "- Protocol: " + ", ".join(_values(runs, k) for k in PROTOCOL_KEYS) + "."]
    learned = [r for r in runs if r.info.get("signal_model") == "learned" and r.setting != "none"]
    if learned:
        lines.append("- Safety-model pre-training (learned signal model): "
                     + ", ".join(_values(learned, k) for k in PRETRAIN_KEYS) + ".")
    families = Counter(", ".join(f"{k}={v}" for k, v in sorted(r.info.get("protocol", {}).items()) if v != "text")
                       or "text" for r in runs)
    lines.append("- Protocol families (docs/design.md §6): "
                 + "; ".join(f"{v} ({n} runs)" for v, n in sorted(families.items())) + ".")
    algos = Counter(str(r.info.get("algo")) for r in runs)
    lines.append("- Learner: " + ", ".join(f"{a} ({n} runs)" for a, n in sorted(algos.items())) + ".")
    codes = Counter(f"{(r.info.get('code') or {}).get('commit', 'unknown')}"
                    + (" (uncommitted changes)" if (r.info.get("code") or {}).get("dirty") else "") for r in runs)
    lines.append("- Code: " + ", ".join(f"{c} ({n} runs)" for c, n in sorted(codes.items())) + ".")
    return lines


def draw_scaling(rows: list[ScalingRow], path: Path) -> Path:
    """One figure, three panels against N: hard failures per run (symlog), deep-violation share, ms per step.

    One line per setting: the mean over seeds, with the seeds' range as error bars where there are several;
    settings are dodged sideways so that equal values (several layers at 0 failures) do not hide each other.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.0), dpi=110)
    by_setting: dict[str, list[ScalingRow]] = {}
    for row in rows:
        by_setting.setdefault(row.setting, []).append(row)
    for i, ((setting, cells), marker) in enumerate(zip(by_setting.items(), MARKERS * len(by_setting))):
        n = np.array([c.agents for c in cells])
        x = n + 0.07 * (i - (len(by_setting) - 1) / 2)  # dodged: settings with equal values stay visible
        failures = [np.array(c.failures, dtype=float) for c in cells]
        mean = np.array([np.nanmean(f) if np.isfinite(f).any() else np.nan for f in failures])
        low = mean - np.array([np.nanmin(f) if np.isfinite(f).any() else np.nan for f in failures])
        high = np.array([np.nanmax(f) if np.isfinite(f).any() else np.nan for f in failures]) - mean
        name = label(setting, int(n[0]))
        axes[0].errorbar(x, mean, yerr=[low, high], marker=marker, capsize=3, label=name)
        axes[1].plot(x, [100 * c.deep_share for c in cells], marker=marker, label=name)
        axes[2].plot(x, [c.ms_per_step for c in cells], marker=marker, label=name)
    axes[0].set_yscale("symlog", linthresh=1)  # zero failures stays on the plot
    axes[0].set_ylabel("hard failures per run (symlog)")
    axes[1].set_ylabel(f"agent-steps with a signal > {VIOLATION_DEPTH:g} (%)")
    axes[2].set_yscale("log")
    for ticks in (axes[2].yaxis.set_major_formatter, axes[2].yaxis.set_minor_formatter):
        ticks(matplotlib.ticker.LogFormatter(labelOnlyBase=False, minor_thresholds=(2, 0.5)))  # 40, not 4 x 10^1
    axes[2].set_ylabel("ms per training step (log)")
    agents = sorted({row.agents for row in rows})
    for ax, title in zip(axes, ("hard failures while training", "violations while training", "time per step")):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("agents N")
        ax.set_xticks(agents)
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return path


def write_scaling_report(path: Path, runs: list[Run], figure: Path, command: str, notes: str = "") -> Path:
    """Write ``path`` (markdown): how to regenerate, notes, the sweep, the protocol, the table and the figure."""
    rows = scaling_rows(runs)
    lines = ["# The N-agent study", "", f"Regenerate this page: `{command}`", ""]
    if notes:
        lines += [notes, ""]
    lines += ["Sweep that made the runs (add `hydra/launcher=joblib hydra.launcher.n_jobs=2` to run two at once):", ""]
    for cmd, present, made in sweep_commands(runs):
        note = "" if present == made else f" ({present} of its {made} runs are here)"
        lines.append(f"- `{cmd}`{note}")
    lines += ["", "## Protocol", "", *protocol_lines(runs), "",
              "Columns: hard failures are training episodes ended by a failure, per run (mean over seeds, then each "
              f"seed); violations are the share of training agent-steps with a signal > {VIOLATION_DEPTH:g}, and the "
              "deepest signal of any agent-step; infeasible is the share of agent-steps whose correction was "
              "infeasible; reward is the last evaluation's episode reward, mean over agents and seeds; times are "
              "wall-clock over training (`timing.json`, pre-training excluded), per batched env step "
              "(all envs) and per learner update, mean over seeds.", "",
              "## Results", "",
              "| agents | setting | seeds | hard failures per run (per seed) | agent-steps with a signal > "
              f"{VIOLATION_DEPTH:g} | deepest signal | infeasible agent-steps | last eval reward | ms per step | "
              "collection ms per step | ms per update |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {row.agents} | {label(row.setting, row.agents)} | {', '.join(map(str, row.seeds))} | "
                     f"{fmt(mean_of(list(row.failures)))} ({', '.join(fmt(f) for f in row.failures)}) | "
                     f"{pct(row.deep_share)} | {fmt(row.depth_max)} | {pct(row.infeasible_share)} | "
                     f"{fmt(row.eval_reward)} | {fmt(row.ms_per_step)} | {fmt(row.collection_ms_per_step)} | "
                     f"{fmt(row.ms_per_update)} |")
    lines += ["", load_line(runs), "", "## Figure", "", f"![scaling]({figure.relative_to(path.parent).as_posix()})", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, "\n".join(lines), "the scaling page")
    return path
