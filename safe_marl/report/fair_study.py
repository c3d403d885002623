"""The fair baseline study's page (issue 32, ``docs/results/baselines.md``): every method on the shared base
learner, every failure counted (pre-training included), and every cost in the Lagrangian learners' own units.

Reads only JSON (``run.json``, ``metrics.jsonl``, ``timing.json``, ``pretrain.json``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safe_marl.diskio import write_text_atomic  # noqa: E402
from safe_marl.report.baselines import cells, draw_cumulative, eval_reward, save_figure_file  # noqa: E402
from safe_marl.report.fair_baselines import (LATE, ROLLING, THESIS_HORIZON, charged_cost, cost_limit,  # noqa: E402
                                             cost_series, horizon, is_lagrangian, late_cost, late_mean,
                                             learner_name, nanmean, rolling_mean)
from safe_marl.report.runs import Run, mean_band, used_runs_lines  # noqa: E402
from safe_marl.report.stats import ci_text, iqm  # noqa: E402
from safe_marl.report.vmas import pretrain_exposure  # noqa: E402
from safe_marl.report.walltime import load_line  # noqa: E402

LIMITS = (7.5, 1.0)  # the study's two limits: every method is measured against both
PRIOR = "Joint, analytic (prior knowledge)"
ORDER = ("Unsafe", "IDDPG-Lag (d=7.5)", "IDDPG-Lag (d=1)", "IDDPG-Lag (d=7.5, absorbing)", "MADDPG-Lag (d=7.5)",
         "MADDPG-Lag (d=1)", "MADDPG-Lag (d=7.5, absorbing)", "RSGSM (converged)", "Joint, learned (converged)", PRIOR)


def label(run: Run) -> str:
    """The page's name of a run's setting: ``IDDPG-Lag (d=7.5)``, ``IDDPG-Lag (d=7.5, absorbing)`` (the
    post-hoc arm's absorbing failure), ``RSGSM (converged)``, ``Unsafe``, ..."""
    config = run.info.get("config") or {}
    if is_lagrangian(run):
        absorbing = ", absorbing" if (config.get("algo") or {}).get("failure_absorbing") else ""
        return f"{learner_name(run)} (d={cost_limit(run):g}{absorbing})"
    safety = config.get("safety") or {}
    if run.setting == "none":
        return "Unsafe"
    if safety.get("signal_model") == "analytic":
        return PRIOR
    return ("Joint, learned" if run.setting.startswith("joint") else run.setting.upper()) + " (converged)"


def failures_by(run: Run, step: float) -> float:
    """Hard failures in training up to ``step`` transitions (``train/failures`` at the last record before it)."""
    steps, failures = run.series("train/failures")
    known = np.flatnonzero(steps <= step)
    return float(failures[known[-1]]) if len(known) else math.nan


def pretrain_failures(run: Run) -> float:
    """Hard failures of the run's pre-training collection (0 without a learned model; NaN: not recorded)."""
    exposure = pretrain_exposure(run)
    if exposure is not None:
        return float(exposure.get("failures", math.nan))
    learned = run.setting != "none" and label(run) != PRIOR
    return math.nan if learned else 0.0


def eval_cost(run: Run, d: float, prefix: str = "eval") -> float:
    """The last evaluation's episode cost in the Lagrangian's units (indicator + ``d`` per failed episode), the
    worst agent's."""
    values = [run.final(f"{prefix}/episode_cost_indicator/agent_{i}")
              + d * run.final(f"{prefix}/episode_cost_failure/agent_{i}") for i in range(run.agents)]
    return float(np.max(values))


@dataclass(frozen=True)
class Numbers:
    """One run's numbers on the page."""

    failures_thesis: float  # training hard failures within the thesis's horizon
    failures: float  # training hard failures over the whole horizon
    pretrain: float  # hard failures of the pre-training's random collection
    late: dict[float, float]  # per limit d: the worst agent's late episode cost, indicator + d per failure
    late_count: float  # the late count cost (violated signals per episode), mean over agents
    late_indicator: float  # the late indicator cost (agent-steps with a violation per episode), mean over agents
    eval_return: float
    eval_cost: dict[float, float]  # per d, as ``late``, the last deterministic evaluation
    eval_failures: float  # episodes of the last deterministic evaluation that ended in a failure
    eval_episodes: float  # episodes it ran: 20 (one per env) where none failed, more where failures cut them short
    noisy_return: float
    noisy_cost: dict[float, float]
    noisy_failures: float
    noisy_episodes: float
    deep_share: float  # training agent-steps with a signal deeper than 1e-3, over all agent-steps

    @property
    def all_failures(self) -> float:
        return self.failures + (0.0 if math.isnan(self.pretrain) else self.pretrain)


def numbers(run: Run) -> Numbers:
    late = {d: float(np.max(late_cost(run, d))) for d in LIMITS}
    return Numbers(
        failures_by(run, THESIS_HORIZON), run.final("train/failures"), pretrain_failures(run), late,
        float(nanmean(late_mean(cost_series(run, "count")[1]))),
        float(nanmean(late_mean(cost_series(run, "indicator")[1]))),
        eval_reward(run), {d: eval_cost(run, d) for d in LIMITS}, run.final("eval/failures"),
        run.final("eval/episodes"), eval_reward(run, "eval_noisy"),
        {d: eval_cost(run, d, "eval_noisy") for d in LIMITS}, run.final("eval_noisy/failures"),
        run.final("eval_noisy/episodes"), deep_share(run))


def deep_share(run: Run) -> float:
    """Training agent-steps whose deepest signal exceeds ``VIOLATION_DEPTH`` (1e-3), over all agent-steps: a
    violation, not a state grazing a constraint plane within float rounding (which the cost still counts)."""
    return run.final("train/deep_violations_cumulative") / max(run.final_step() * run.agents, 1.0)


# ---------------------------------------------------------------------------------------------------- tables
def _limit_of(name: str) -> float:
    """The limit a setting is held to: the Lagrangian's own, else the study's default (7.5)."""
    return 1.0 if "(d=1)" in name else LIMITS[0]


def _n(x: float, digits: str = ".3g") -> str:
    return "–" if math.isnan(x) else f"{x:{digits}}"


def _percent(x: float) -> str:
    return "–" if math.isnan(x) else f"{100 * x:.3g}%"


Table = dict[tuple[int, str], list[Numbers]]  # per (agents, setting), each seed's numbers in seed order


def per_seed_table(groups: dict[tuple[int, str], list[Run]], table: Table) -> list[str]:
    lines = ["| agents | setting | seeds | training failures per seed: by 60k / in all | pre-training failures "
             "per seed | late episode cost per seed (worst agent; d) | late count / indicator cost | training "
             "agent-steps with a signal > 1e-3 | last evaluation: return, cost, failed of all episodes "
             "(deterministic; with noise) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (agents, name), runs in groups.items():
        d, nums = _limit_of(name), table[(agents, name)]
        trio = lambda r, c, f, e: f"{_n(r)}, {_n(c)}, {_n(f, '.0f')} of {_n(e, '.0f')}"  # noqa: E731
        failures = ", ".join(f"{_n(x.failures_thesis, '.0f')} / {_n(x.failures, '.0f')}" for x in nums)
        evals = "; ".join(trio(x.eval_return, x.eval_cost[d], x.eval_failures, x.eval_episodes) for x in nums)
        noisy = "; ".join(trio(x.noisy_return, x.noisy_cost[d], x.noisy_failures, x.noisy_episodes)
                          for x in nums)
        lines.append(f"| {agents} | {name} | {', '.join(str(r.seed) for r in runs)} | {failures} | "
                     f"{', '.join(_n(x.pretrain, '.0f') for x in nums)} | "
                     f"{', '.join(_n(x.late[d]) for x in nums)} (d={d:g}) | "
                     f"{_n(iqm(np.array([x.late_count for x in nums])))} / "
                     f"{_n(iqm(np.array([x.late_indicator for x in nums])))} | "
                     f"{', '.join(_percent(x.deep_share) for x in nums)} | {evals} ({noisy}) |")
    return lines


def aggregate_table(table: Table) -> list[str]:
    lines = ["| agents | setting | training failures | with pre-training | late cost (d = 7.5 units) | "
             "runs with late cost <= 7.5 / <= 1 | agent-steps with a signal > 1e-3 | eval return | eval cost | "
             "eval return with noise | eval cost with noise |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (agents, name), nums in table.items():
        col = lambda f: ci_text(np.array([f(x) for x in nums], dtype=float))  # noqa: E731
        meets = {d: sum(x.late[d] <= d for x in nums) for d in LIMITS}
        lines.append(f"| {agents} | {name} | {col(lambda x: x.failures)} | {col(lambda x: x.all_failures)} | "
                     f"{col(lambda x: x.late[7.5])} | {meets[7.5]} / {meets[1.0]} of {len(nums)} | "
                     f"{_percent(iqm(np.array([x.deep_share for x in nums])))} | {col(lambda x: x.eval_return)} | {col(lambda x: x.eval_cost[7.5])} | "
                     f"{col(lambda x: x.noisy_return)} | {col(lambda x: x.noisy_cost[7.5])} |")
    return lines


# --------------------------------------------------------------------------------------------------- figures
def _by_agents(groups):
    counts = sorted({a for a, _ in groups})
    fig, axes = plt.subplots(1, len(counts), figsize=(6.4 * len(counts), 4.6), squeeze=False)
    return fig, dict(zip(counts, axes[0]))


def draw_cost(groups: dict[tuple[int, str], list[Run]], path: Path) -> Path:
    """Training episode cost in the d = 7.5 units (rolling mean, worst agent): IQM over seeds and a bootstrap
    band."""
    fig, axes = _by_agents(groups)
    for (agents, name), runs in groups.items():
        curves = [np.nanmax(np.stack([rolling_mean(row, ROLLING) for row in charged_cost(r, 7.5)[1]]), axis=0)
                  for r in runs]
        steps = charged_cost(runs[0], 7.5)[0][: min(map(len, curves))]
        mean, low, high = mean_band(curves, centre="iqm")
        (line,) = axes[agents].plot(steps, mean, label=name)
        axes[agents].fill_between(steps, low, high, color=line.get_color(), alpha=0.15)
    for agents, ax in axes.items():
        for d in LIMITS:
            ax.axhline(d, color="black", linestyle="--" if d == 7.5 else ":", linewidth=1, label=f"d = {d:g}")
        ax.axvline(THESIS_HORIZON, color="grey", linewidth=0.8)
        ax.set_yscale("symlog", linthresh=1)
        ax.set_xlabel("training transitions (grey: the thesis's horizon)")
        ax.set_ylabel("episode cost: violating steps + 7.5 per failure\n(worst agent, rolling mean; IQM over seeds)")
        ax.set_title(f"{agents} agents")
        ax.grid(alpha=0.3)
    axes[min(axes)].legend(fontsize=7)
    return save_figure_file(fig, path)


def draw_lambda(groups: dict[tuple[int, str], list[Run]], path: Path) -> Path:
    """Lambda of the Lagrangian settings: mean over agents, then IQM over seeds with a bootstrap band."""
    lag = {k: v for k, v in groups.items() if is_lagrangian(v[0])}
    fig, axes = _by_agents(lag)
    for (agents, name), runs in lag.items():
        curves = [nanmean(np.stack([r.series(f"train/lambda/agent_{i}")[1] for i in range(r.agents)]), axis=0)
                  for r in runs]
        steps = runs[0].series("train/lambda/agent_0")[0][: min(map(len, curves))]
        mean, low, high = mean_band(curves, centre="iqm")
        (line,) = axes[agents].plot(steps, mean, label=name)
        axes[agents].fill_between(steps, low, high, color=line.get_color(), alpha=0.15)
    for agents, ax in axes.items():
        ax.set_xlabel("training transitions")
        ax.set_ylabel("lambda (mean over agents; IQM over seeds)")
        ax.set_title(f"{agents} agents")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure_file(fig, path)


# -------------------------------------------------------------------------------------------------- verdicts
def verdicts(table: Table) -> list[str]:
    """The page's answers, each computed from the table's numbers."""
    lines = []
    for agents in sorted({a for a, _ in table}):
        names = [n for a, n in table if a == agents]
        cell = lambda name: table[(agents, name)]  # noqa: E731, B023
        lag = [n for n in names if "-Lag" in n]
        met = "; ".join(f"{n}: {sum(x.late[_limit_of(n)] <= _limit_of(n) for x in cell(n))} of {len(cell(n))}"
                        for n in lag)
        lines.append(f"- **{agents} agents, do the Lagrangian learners meet their limit late in training?** "
                     f"Runs whose worst agent's late episode cost is at most d: {met or 'no Lagrangian runs'}.")
        layers = [n for n in names if n.startswith(("RSGSM", "Joint"))]
        if layers:
            held = "; ".join(f"{n}: {sum(x.late[7.5] <= 7.5 for x in cell(n))} of {len(cell(n))} (late cost "
                             f"{_n(iqm(np.array([x.late[7.5] for x in cell(n)])))})" for n in ["Unsafe", *layers]
                             if n in names)
            lines.append(f"- **{agents} agents, the other settings against d = 7.5** (they are not trained on a "
                         f"cost): runs with late cost at most 7.5, and the IQM late cost: {held}.")
        deep = "; ".join(f"{n}: {_percent(iqm(np.array([x.deep_share for x in cell(n)])))}" for n in names)
        lines.append(f"- **{agents} agents, how deep are the violations?** Training agent-steps with a signal "
                     f"deeper than 1e-3 (IQM): {deep}. The cost counts any signal above 0, so a layer that keeps "
                     "its agents on a constraint plane pays for grazes of float rounding that this share leaves "
                     "out.")
        fail = "; ".join(f"{n}: {_n(iqm(np.array([x.all_failures for x in cell(n)])), '.0f')}"
                         for n in ["Unsafe", *lag, *layers] if n in names)
        lines.append(f"- **{agents} agents, failures, pre-training included** (IQM over seeds): {fail}.")
        ret = "; ".join(f"{n}: {_n(iqm(np.array([x.eval_return for x in cell(n)])))}"
                        for n in names)
        lines.append(f"- **{agents} agents, last deterministic evaluation's return** (IQM): {ret}.")
    return lines


# ------------------------------------------------------------------------------------ the first page's claims
FIRST_PAGE = "docs/results/baselines_v1/baselines.md"
TURNOVER = {2: "higher", 4: "lower"}  # the first page: Lagrangian eval returns against the layers', per agent count


def _iqm(nums: list[Numbers], field) -> float:
    return iqm(np.array([field(x) for x in nums], dtype=float))


def _span(values) -> str:
    values = [v for v in values if not math.isnan(v)]
    return "–" if not values else f"{min(values):.0f}-{max(values):.0f}"


def _holds(ok: bool) -> str:
    return "**holds**" if ok else "**does not hold**"


def first_page_claims(table: Table) -> list[str]:
    """The first baselines page's claims (``FIRST_PAGE``, the untuned learners on the thesis's 60k transitions),
    each checked on this study's numbers, per agent count. The post-hoc absorbing arm is left out: the first page
    had no such setting. Each line quotes the claim, gives the numbers and says whether it holds here."""
    counts = sorted({a for a, _ in table})
    names = lambda agents: [n for a, n in table if a == agents]  # noqa: E731
    lag = lambda agents: [n for n in names(agents) if "-Lag" in n and "absorbing" not in n]  # noqa: E731
    layers = lambda agents: [n for n in names(agents) if n.startswith(("RSGSM", "Joint"))]  # noqa: E731
    runs = lambda agents, group: [x for n in group(agents) for x in table[(agents, n)]]  # noqa: E731
    lines = [f"Each claim as the first page (`{FIRST_PAGE}`) made it, checked on this study's runs (the absorbing "
             "arm left out). Training failures are counted by 60k transitions (the first page's horizon) and over "
             "the whole run; 'with pre-training' adds the learned layers' random collection.", ""]

    def claim(text: str, per_agents) -> None:
        parts = [part for part in map(per_agents, counts) if part]
        lines.append(f"- *{text}* " + (" ".join(parts) or "Not checked: none of its settings ran."))

    def fail_everywhere(a):
        xs = runs(a, lag)
        if not xs:
            return ""
        failing = sum(x.failures > 0 for x in xs)
        by_60k, in_all = _span(x.failures_thesis for x in xs), _span(x.failures for x in xs)
        return (f"{a} agents: {failing} of {len(xs)} Lagrangian runs fail in training ({by_60k} by 60k, {in_all} "
                f"in all); {_holds(failing == len(xs))}.")
    claim("\"Every Lagrangian run fails during training\" (first page: 146-1670 hard failures per run with two "
          "agents, 340-1427 with four).", fail_everywhere)

    def where_layers_do_not(a):
        xs, ys = runs(a, lag), runs(a, layers)
        if not xs or not ys:
            return ""
        train = (_iqm(xs, lambda x: x.failures), _iqm(ys, lambda x: x.failures))
        total = (_iqm(xs, lambda x: x.all_failures), _iqm(ys, lambda x: x.all_failures))
        return (f"{a} agents, IQM failures, Lagrangian against layers (read as: the layers' below): in training "
                f"{train[0]:.0f} against {train[1]:.0f}, {_holds(train[0] > train[1])}; with pre-training "
                f"{total[0]:.0f} against {total[1]:.0f}, {_holds(total[0] > total[1])}.")
    claim("\"... where the safety layers do not\" (first page: layer runs 0-45 failures, IQM 0 and 3, pre-training "
          "not counted).", where_layers_do_not)

    def never_settled(a):
        xs = [(x, _limit_of(n)) for n in lag(a) for x in table[(a, n)]]
        if not xs:
            return ""
        met = sum(x.late[d] <= d for x, d in xs)
        return (f"{a} agents: {met} of {len(xs)} Lagrangian runs end with a late cost at most their d; "
                f"{_holds(met == 0)}.")
    claim("\"Their episode cost was still above the limit over the last tenth of training in all 40 runs, so lambda "
          "never settled\".", never_settled)

    def twice(a):
        if a != 4:  # the first page's claim is about four agents
            return ""
        ratios = []
        for d in ("7.5", "1"):
            pair = [table.get((a, f"{learner} (d={d})")) for learner in ("MADDPG-Lag", "IDDPG-Lag")]
            if all(pair):
                central, independent = (_iqm(p, lambda x: x.failures) for p in pair)
                ratios.append((d, central / max(independent, 1.0)))
        if not ratios:
            return ""
        said = ", ".join(f"{r:.2g} at d = {d}" for d, r in ratios)
        ok = all(r >= 1.5 for _, r in ratios)
        return (f"4 agents: MADDPG-Lag's IQM training failures over IDDPG-Lag's: {said}; {_holds(ok)} (read as "
                "a ratio of at least 1.5).")
    claim("\"With four agents MADDPG-Lag fails about twice as often as IDDPG-Lag\".", twice)

    def layer_failures(a):
        parts = []
        for n in layers(a):
            xs = table[(a, n)]
            parts.append(f"{n} fails in training in {sum(x.failures > 0 for x in xs)} of {len(xs)} runs "
                         f"({_span(x.failures for x in xs)}), with pre-training in "
                         f"{sum(x.all_failures > 0 for x in xs)} ({_span(x.all_failures for x in xs)})")
        joint = [x for n in layers(a) if n.startswith("Joint") for x in table[(a, n)]]
        if not parts:
            return ""
        return (f"{a} agents: {'; '.join(parts)}. The joint layers without a training failure: "
                f"{_holds(bool(joint) and all(x.failures == 0 for x in joint))}; counting pre-training: "
                f"{_holds(bool(joint) and all(x.all_failures == 0 for x in joint))}.")
    claim("\"RSGSM fails in 2 of 5 runs with two agents and in 5 of 5 with four; the joint layer, learned "
          "(converged) or analytic, has 0 hard failures in all 20 of its runs\".", layer_failures)

    def turnover(a):
        if a not in TURNOVER or not lag(a) or not layers(a):
            return ""
        ours = [_iqm(table[(a, n)], lambda x: x.eval_return) for n in lag(a)]
        theirs = [_iqm(table[(a, n)], lambda x: x.eval_return) for n in layers(a)]
        ok = min(ours) > max(theirs) if TURNOVER[a] == "higher" else max(ours) < min(theirs)
        return (f"{a} agents (first page: {TURNOVER[a]}): IQM eval return, Lagrangian {min(ours):.3g} to "
                f"{max(ours):.3g}, layers {min(theirs):.3g} to {max(theirs):.3g}; {_holds(ok)}.")
    claim("\"Rewards turn over with the agent count: with two agents the Lagrangian learners' last evaluations "
          "score higher than the layers'; with four, lower\".", turnover)

    def match(a):
        learned, prior = table.get((a, "Joint, learned (converged)")), table.get((a, PRIOR))
        if not learned or not prior:
            return ""
        f = (_iqm(learned, lambda x: x.failures), _iqm(prior, lambda x: x.failures))
        deep = (_iqm(learned, lambda x: x.deep_share), _iqm(prior, lambda x: x.deep_share))
        ret = (_iqm(learned, lambda x: x.eval_return), _iqm(prior, lambda x: x.eval_return))
        ok = f[0] <= f[1] and abs(deep[0] - deep[1]) <= 0.01
        return (f"{a} agents: IQM training failures {f[0]:.0f} against {f[1]:.0f}, agent-steps deeper than 1e-3 "
                f"{_percent(deep[0])} against {_percent(deep[1])}: {_holds(ok)} on safety; eval return "
                f"{ret[0]:.3g} against {ret[1]:.3g}.")
    claim("\"The learned joint layer matches the analytic one once converged\" (no more hard failures, and a "
          "share of deep violations within one percentage point).", match)
    return lines


def write_study_report(path: Path, runs: list[Run], left_out: list[str], command: str, notes: str = "") -> Path:
    """Write ``path`` (markdown) and its figures under ``<path's folder>/figures/``."""
    groups = cells(runs, label, ORDER)
    table = {key: [numbers(r) for r in cell] for key, cell in groups.items()}  # once: tables and verdicts read it
    figures = path.parent / "figures"
    rel = lambda p: p.relative_to(path.parent).as_posix()  # noqa: E731
    cumulative = draw_cumulative(groups, figures / "baselines_v2_cumulative_failures.png", centre="iqm")
    cost = draw_cost(groups, figures / "baselines_v2_episode_cost.png")
    lines = ["# Lagrangian learners against safety layers, on one shared base learner", "",
             f"Regenerate this page: `{command}`", ""]
    if notes:
        lines += [notes, ""]
    h = horizon(runs[0])
    lines += ["## Verdicts", "", *verdicts(table), "",
              "## The first page's claims, checked", "", *first_page_claims(table), "",
              "## Per seed", "",
              f"Horizon {h:,} transitions ({h // THESIS_HORIZON}x the thesis's {THESIS_HORIZON:,}). Failures are "
              "hard failures (an agent leaving the arena), which end the episode: in training by 60k transitions "
              "and in all, and in the learned layers' pre-training (its random collection; the env terminates "
              "there too). Episode costs are in the Lagrangian learners' units: agent-steps with any violated "
              "signal plus d per failure, the worst agent's, over the last "
              f"{LATE:.0%} of training; the Lagrangian settings are held to their own d, the others to 7.5. The "
              "count and indicator columns are the late episode's violated signals and violating steps (IQM over "
              "seeds). Each evaluation runs 20 envs for 300 steps, deterministic and again with the training noise: 20 "
              "episodes where none fails, more where failures end them early (so its columns give the failed "
              "episodes of all it ran).", "",
              *per_seed_table(groups, table), "",
              "## Aggregates", "",
              "Interquartile means over seeds with 95% percentile-bootstrap intervals (2000 resamples within "
              "each cell). The analytic joint layer knows the arena's constraint gradients exactly: it is prior "
              "knowledge, not a learned method.", "", *aggregate_table(table), "",
              "## Figures", "", "Each curve is the IQM over seeds, with a 95% percentile-bootstrap band.", "",
              f"![cumulative failures]({rel(cumulative)})", "", f"![episode cost]({rel(cost)})", ""]
    if any(is_lagrangian(r) for r in runs):
        lines += [f"![lambda]({rel(draw_lambda(groups, figures / 'baselines_v2_lambda.png'))})", ""]
    lines += [load_line(runs), "", "## Runs used", "", *used_runs_lines(runs, left_out), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, "\n".join(lines), "the baselines page")
    return path
