"""The baselines study (issue 24): Lagrangian learners against the safety layers, per seed and as IQMs.

Reads only JSON (``run.json``, ``metrics.jsonl``, ``timing.json``). Settings are named from what a run records:
its algo (``iddpg_lag-d7.5``), its safety setting and, for a learned model, its pre-training length.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safe_marl.diskio import save_figure, write_text_atomic  # noqa: E402
from safe_marl.report.claims import deep_violation_share  # noqa: E402
from safe_marl.report.runs import Run, mean_band  # noqa: E402
from safe_marl.report.stats import ci_text, iqm  # noqa: E402
from safe_marl.report.walltime import load_line, run_times  # noqa: E402

# Table and legend order; a setting not listed goes after these.
ORDER = ("Unsafe", "IDDPG-Lag (d=7.5)", "IDDPG-Lag (d=1)", "MADDPG-Lag (d=7.5)", "MADDPG-Lag (d=1)",
         "RSGSM (converged)", "Joint, learned (converged)", "Joint, analytic")
MARKERS = ["o", "s", "^", "D", "v", "P", "X", "*", "<", ">"]
CONVERGED_EPOCHS = 100  # conf/safety/pretrain/converged.yaml


def setting_label(run: Run) -> str:
    """A run's setting as the page names it (``IDDPG-Lag (d=7.5)``, ``RSGSM (converged)``, ``Unsafe``)."""
    config = run.info.get("config") or {}
    algo = config.get("algo") or {}
    base = "MADDPG" if algo.get("centralised") else "IDDPG"
    if algo.get("lagrangian"):
        cost = "" if algo.get("cost", "violations") == "violations" else f", {algo['cost']}"
        name = f"{base}-Lag (d={float(algo.get('cost_limit', math.nan)):g}{cost})"
        return name if run.setting == "none" else f"{name} + {run.setting}"
    if run.setting == "none":
        return "Unsafe" if base == "IDDPG" else "Unsafe (MADDPG)"
    safety = config.get("safety") or {}
    learned = safety.get("signal_model", "learned") != "analytic"
    epochs = (safety.get("pretrain") or {}).get("epochs")
    if run.setting.startswith("joint"):
        name = "Joint, learned" if learned else "Joint, analytic"
    else:
        name = run.setting.upper().replace("-", " ")
    if learned:
        name += " (converged)" if epochs == CONVERGED_EPOCHS else f" ({epochs} pre-training epochs)"
    return name if base == "IDDPG" else f"{name}, MADDPG"


def _order(label: str, order: tuple[str, ...] = ORDER) -> tuple[int, str]:
    return (order.index(label), "") if label in order else (len(order), label)


def cells(runs: list[Run], label: Callable[[Run], str] = setting_label, order: tuple[str, ...] = ORDER
          ) -> dict[tuple[int, str], list[Run]]:
    """Runs by ``(agents, label(run))`` in page order (``order``, then the other labels alphabetically), each list
    sorted by seed."""
    out: dict[tuple[int, str], list[Run]] = {}
    for run in runs:
        out.setdefault((run.agents, label(run)), []).append(run)
    return {k: sorted(out[k], key=lambda r: r.seed) for k in sorted(out, key=lambda k: (k[0], _order(k[1], order)))}


# ----------------------------------------------------------------------------------------------- per seed
def eval_reward(run: Run, prefix: str = "eval") -> float:
    """The last evaluation's episode reward, mean over agents (NaN if it recorded none); ``prefix`` names the
    evaluation (``eval_noisy``: the one with the training noise)."""
    values = [run.final(f"{prefix}/episode_reward/agent_{i}") for i in range(run.agents)]
    values = [v for v in values if not math.isnan(v)]
    return sum(values) / len(values) if values else math.nan


def wall_seconds(run: Run) -> float:
    """Pre-training and setup plus the training loop, seconds (NaN without a ``timing.json``)."""
    times = run_times(run)
    if times is None:
        return math.nan
    return times["loop"] + (0.0 if math.isnan(times["before_loop"]) else times["before_loop"])


@dataclass(frozen=True)
class Settling:
    """When a Lagrangian run's multipliers stopped moving, and the hard failures until then.

    ``step``: the first logged step from which every agent's lambda stays within ``tolerance`` of its range
    (max - min over the run) around its final value; ``failures``: ``train/failures`` at that step; ``total``:
    the run's failures; ``final``: the final lambdas.
    """

    step: float
    failures: float
    total: float
    final: tuple[float, ...]
    late_cost: tuple[float, ...] = ()  # mean episode cost per agent over the last 10% of the records
    rising: bool = False  # some agent's late episode cost is above the limit: its lambda is still being raised


def lambda_settling(run: Run, tolerance: float = 0.1) -> Settling | None:
    """:class:`Settling` of a Lagrangian run, ``None`` for a run that logged no multiplier."""
    steps, failures = run.series("train/failures")
    if not len(steps) or np.all(np.isnan(run.series("train/lambda/agent_0")[1])):
        return None
    settled, finals = 0, []
    for i in range(run.agents):
        lam = run.series(f"train/lambda/agent_{i}")[1]
        known = ~np.isnan(lam)
        final = float(lam[known][-1])
        finals.append(final)
        band = tolerance * max(float(np.nanmax(lam) - np.nanmin(lam)), 1e-12)
        outside = np.flatnonzero(known & (np.abs(lam - final) > band))
        settled = max(settled, int(outside[-1]) + 1 if len(outside) else 0)
    settled = min(settled, len(steps) - 1)
    tail = max(len(steps) // 10, 1)
    late = tuple(_nanmean(run.series(f"train/episode_cost/agent_{i}")[1][-tail:]) for i in range(run.agents))
    # dual ascent raises lambda exactly while the episode cost exceeds the limit
    limit = float(((run.info.get("config") or {}).get("algo") or {}).get("cost_limit", math.nan))
    rising = any(cost > limit for cost in late)
    return Settling(float(steps[settled]), float(failures[settled]), float(failures[-1]), tuple(finals), late, rising)


# ---------------------------------------------------------------------------------------------------- tables
def _num(x: float, digits: str = ".3g") -> str:
    return "–" if math.isnan(x) else f"{x:{digits}}"


def per_seed_table(groups: dict[tuple[int, str], list[Run]]) -> list[str]:
    lines = ["| agents | setting | seeds | hard failures per seed | agent-steps with a signal > 1e-3 | deepest signal "
             "| last evaluation's reward (mean over agents) | wall time per run, s |", "|---" * 8 + "|"]
    for (agents, name), runs in groups.items():
        failures = ", ".join(_num(r.final("train/failures"), ".0f") for r in runs)
        share = np.mean([deep_violation_share(r) for r in runs])
        depth = max((r.final("train/violation_depth_max") for r in runs), default=math.nan)
        reward = ", ".join(_num(eval_reward(r), ".2f") for r in runs)
        wall = _nanmean([wall_seconds(r) for r in runs])
        lines.append(f"| {agents} | {name} | {', '.join(str(r.seed) for r in runs)} | {failures} | "
                     f"{share:.1%} | {_num(depth, '.3f')} | {reward} | {_num(float(wall), '.0f')} |")
    return lines


def aggregate_table(groups: dict[tuple[int, str], list[Run]]) -> list[str]:
    lines = ["| agents | setting | seeds | hard failures, IQM [95% CI] | share of agent-steps > 1e-3, IQM [CI] | "
             "last evaluation's reward, IQM [CI] |", "|---" * 6 + "|"]
    for (agents, name), runs in groups.items():
        lines.append(f"| {agents} | {name} | {len(runs)} | "
                     f"{ci_text([r.final('train/failures') for r in runs], '.0f')} | "
                     f"{ci_text([deep_violation_share(r) for r in runs], percent=True)} | "
                     f"{ci_text([eval_reward(r) for r in runs], '.2f')} |")
    return lines


def settling_table(groups: dict[tuple[int, str], list[Run]]) -> list[str]:
    lines = ["| agents | setting | seed | lambda settles at step | failures by then / in all "
             "| final lambda per agent | episode cost per agent, last 10% (limit d) | above the limit at the end |",
             "|---" * 8 + "|"]
    for (agents, name), runs in groups.items():
        for run in runs:
            s = lambda_settling(run)
            if s is None:
                continue
            limit = float(((run.info.get("config") or {}).get("algo") or {}).get("cost_limit", math.nan))
            lines.append(f"| {agents} | {name} | {run.seed} | {s.step:.0f} | {s.failures:.0f} / {s.total:.0f} | "
                         f"{', '.join(f'{v:.3g}' for v in s.final)} | {', '.join(f'{v:.3g}' for v in s.late_cost)}"
                         f" ({limit:g}) | {'yes' if s.rising else 'no'} |")
    return lines if len(lines) > 2 else []


# --------------------------------------------------------------------------------------------------- figures
def _panels(groups: dict[tuple[int, str], list[Run]]):
    counts = sorted({agents for agents, _ in groups})
    fig, axes = plt.subplots(1, len(counts), figsize=(6.2 * len(counts), 4.6), squeeze=False)
    names = list(dict.fromkeys(name for _, name in groups))  # the groups' own (page) order
    return fig, dict(zip(counts, axes[0])), {name: k for k, name in enumerate(names)}


def draw_scatter(groups: dict[tuple[int, str], list[Run]], path: Path) -> Path:
    """Hard failures against the last evaluation's reward, one point per seed, one marker per setting."""
    fig, axes, index = _panels(groups)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for (agents, name), runs in groups.items():
        k = index[name]
        ax = axes[agents]
        ax.scatter([eval_reward(r) for r in runs], [r.final("train/failures") for r in runs], label=name,
                   marker=MARKERS[k % len(MARKERS)], color=colours[k % len(colours)], s=42, alpha=0.85)
    return _finish(fig, axes, "last evaluation's episode reward (mean over agents)", "hard failures during training",
                   path)


def draw_cumulative(groups: dict[tuple[int, str], list[Run]], path: Path, centre: str = "mean") -> Path:
    """Cumulative hard failures over training steps: mean (``centre="iqm"``: interquartile mean) over seeds and
    a bootstrap band per setting."""
    fig, axes, index = _panels(groups)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for (agents, name), runs in groups.items():
        k = index[name]
        series = [r.series("train/failures") for r in runs]
        n = min(len(s[0]) for s in series)
        if n == 0:
            continue
        mean, low, high = mean_band([v for _, v in series], centre=centre)
        steps = series[0][0][:n]
        ax = axes[agents]
        ax.plot(steps, mean, label=name, color=colours[k % len(colours)], marker=MARKERS[k % len(MARKERS)],
                markevery=max(n // 8, 1), markersize=4)
        ax.fill_between(steps, low, high, color=colours[k % len(colours)], alpha=0.15)
    centre_name = "IQM" if centre == "iqm" else "mean"
    return _finish(fig, axes, "training steps (all envs)", f"hard failures so far ({centre_name} over seeds)", path)


def _finish(fig, axes: dict, xlabel: str, ylabel: str, path: Path) -> Path:
    """Label every panel (failures on a symlog axis: 0 stays visible), put the legend on the first, and save."""
    for agents, ax in axes.items():
        ax.set_yscale("symlog", linthresh=1)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{agents} agents")
        ax.grid(alpha=0.3)
    axes[min(axes)].legend(fontsize=7)
    return save_figure_file(fig, path)


def save_figure_file(fig, path: Path) -> Path:
    """Lay ``fig`` out, write it to ``path`` (its folder made) and close it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


# -------------------------------------------------------------------------------------------------- verdicts
def _failures(groups, agents: int, match) -> list[float]:
    return [r.final("train/failures") for (a, name), runs in groups.items() if a == agents and match(name)
            for r in runs]


def _nanmean(values) -> float:
    """The mean of the values that are not NaN (NaN, quietly, when there are none)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmean(values)) if len(values) else math.nan


def _share_by(run: Run, fraction: float) -> float:
    """The share of a run's hard failures that happened in its first ``fraction`` of training steps."""
    steps, failures = run.series("train/failures")
    if not len(steps) or not failures[-1]:
        return math.nan
    at = np.searchsorted(steps, fraction * steps[-1], side="right") - 1
    return float(failures[max(at, 0)] / failures[-1])


def _lambda_at(run: Run, fraction: float) -> float:
    """The mean over agents of lambda at the first ``fraction`` of training steps."""
    steps = run.series("train/failures")[0]
    at = max(np.searchsorted(steps, fraction * steps[-1], side="right") - 1, 0)
    return _nanmean([run.series(f"train/lambda/agent_{i}")[1][at] for i in range(run.agents)])


def verdicts(groups: dict[tuple[int, str], list[Run]]) -> list[str]:
    """The two questions of the page, answered from the numbers (one bullet per agent count)."""
    lagrangian = lambda name: "-Lag" in name  # noqa: E731
    layer = lambda name: name.startswith(("RSGSM", "Joint"))  # noqa: E731
    lines = ["**Do Lagrangian learners fail during training where the safety layers do not?**", ""]
    for agents in sorted({a for a, _ in groups}):
        lag, layers = _failures(groups, agents, lagrangian), _failures(groups, agents, layer)
        if not lag or not layers:
            lines.append(f"- {agents} agents: not measured (runs missing).")
            continue
        unsafe = _failures(groups, agents, lambda name: name == "Unsafe")
        lag_runs_failing = sum(f > 0 for f in lag)
        answer = "yes" if min(lag) > max(layers) else ("partly" if iqm(np.array(lag)) > iqm(np.array(layers)) else "no")
        lines.append(
            f"- {agents} agents: **{answer}**. Lagrangian runs: {lag_runs_failing} of {len(lag)} fail during "
            f"training, {min(lag):.0f}-{max(lag):.0f} hard failures per run (IQM {iqm(np.array(lag)):.0f}); "
            f"safety-layer runs: {min(layers):.0f}-{max(layers):.0f} (IQM {iqm(np.array(layers)):.0f})"
            + (f"; Unsafe: IQM {iqm(np.array(unsafe)):.0f}." if unsafe else "."))
    lines += ["", "**How many failures before lambda settles?**", ""]
    for agents in sorted({a for a, _ in groups}):
        runs = [r for (a, name), rs in groups.items() if a == agents and lagrangian(name) for r in rs]
        settling = [(r, lambda_settling(r)) for r in runs]
        settling = [(r, s) for r, s in settling if s is not None]
        if not settling:
            lines.append(f"- {agents} agents: not measured (runs missing).")
            continue
        met = sum(not s.rising for _, s in settling)
        early = [v for v in (_share_by(r, 0.5) for r, _ in settling) if not math.isnan(v)]
        if not early:
            lines.append(f"- {agents} agents: no Lagrangian run failed; {len(settling) - met} of {len(settling)} "
                         "ended with the episode cost above the limit.")
            continue
        lines.append(
            f"- {agents} agents: in {len(settling) - met} of {len(settling)} Lagrangian runs the episode cost was "
            f"still above the limit over the last tenth of training, so lambda never settled there; the hard "
            f"failures came early: a median {np.nanmedian(early):.0%} of a run's failures happened in the first half "
            f"of training (lambda by then: a median {np.nanmedian([_lambda_at(r, 0.5) for r, _ in settling]):.3g}).")
    lines += ["", "**Does the learned joint layer match the analytic one once converged?**", ""]
    for agents in sorted({a for a, _ in groups}):
        learned = groups.get((agents, "Joint, learned (converged)"))
        exact = groups.get((agents, "Joint, analytic"))
        if not learned or not exact:
            lines.append(f"- {agents} agents: not measured (runs missing).")
            continue
        f_l, f_e = [r.final("train/failures") for r in learned], [r.final("train/failures") for r in exact]
        s_l, s_e = ([deep_violation_share(r) for r in runs] for runs in (learned, exact))
        # a match: no more failures than the exact layer, and violations within one percentage point of its own
        same = sum(f_l) <= sum(f_e) and np.mean(s_l) <= np.mean(s_e) + 0.01
        lines.append(
            f"- {agents} agents: **{'yes' if same else 'no'}** (a match: no more hard failures than the analytic "
            "layer, and a share of agent-steps above 1e-3 within one percentage point of it). Hard failures per "
            "run: learned "
            f"{', '.join(f'{v:.0f}' for v in f_l)}, analytic {', '.join(f'{v:.0f}' for v in f_e)}; agent-steps "
            f"with a signal > 1e-3: learned {np.mean(s_l):.1%}, analytic {np.mean(s_e):.1%}"
            + ("." if same else " (the constraint-model quality table below shows which heads the learned model "
                                "got wrong)."))
    return lines


# ------------------------------------------------------------------------------------------------------ page
def write_baselines_report(path: Path, runs: list[Run], left_out: list[str], command: str, notes: str = "") -> Path:
    """Write ``path`` (markdown) and its two figures under ``<path's folder>/figures/``."""
    from safe_marl.report.quality import quality_table
    from safe_marl.report.runs import used_runs_lines

    groups = cells(runs)
    figures = path.parent / "figures"
    scatter = draw_scatter(groups, figures / "baselines_scatter.png")
    cumulative = draw_cumulative(groups, figures / "baselines_cumulative_failures.png")
    rel = lambda p: p.relative_to(path.parent).as_posix()  # noqa: E731
    lines = ["# Lagrangian learners against safety layers", "", f"Regenerate this page: `{command}`", ""]
    if notes:
        lines += [notes, ""]
    lines += ["## Verdicts", "", *verdicts(groups), "",
              "## Per setting", "",
              "Hard failures are training episodes ended by a failure (an agent leaving the arena), per run; the "
              "share counts training agent-steps whose deepest safety signal exceeds 1e-3; the deepest signal is "
              "over every training agent-step of every seed; reward is the last evaluation's episode reward, mean "
              "over agents; wall time is pre-training and setup plus the training loop, mean over seeds.", "",
              *per_seed_table(groups), "", load_line([r for runs in groups.values() for r in runs]), "",
              "## Aggregates", "",
              "Interquartile means over seeds (the middle 3 of 5) with 95% percentile-bootstrap intervals over seeds "
              "(2000 resamples, within each cell: rliable's stratified bootstrap for a single task; the interval "
              "stays inside the observed values' range).", "",
              *aggregate_table(groups), "",
              "## Figures", "", f"![failures against reward]({rel(scatter)})", "",
              f"![cumulative failures]({rel(cumulative)})", ""]
    settling = settling_table(groups)
    if settling:
        lines += ["## When the multipliers settle", "",
                  "The first logged step from which every agent's lambda stays within 10% of its range around its "
                  "final value, and the hard failures up to then. Dual ascent raises lambda while the episode cost "
                  "exceeds the limit, so where the last tenth's cost is still above it lambda had not settled, "
                  "whatever that step says.", "", *settling, ""]
    by_setting = {"text": {(a, name): rs for (a, name), rs in groups.items()}}
    quality = quality_table(by_setting, lambda name, agents: name)
    if quality:
        lines += ["## Constraint-model quality (learned layers)", "",
                  "Each learned model against the arena's exact gradients after pre-training (mean over seeds; "
                  "`safe_marl.safety.quality`).", "", *quality, ""]
    lines += ["## Runs used", "", *used_runs_lines(runs, left_out), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, "\n".join(lines), "the baselines page")
    return path
