"""The thesis's figures 4.1-4.8 redrawn over seeds (every seed as a thin line, their mean and its 95% bootstrap
interval, EMA-0.6 curves), plus violations and the seeds' regimes (one point per seed)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safe_marl.diskio import save_figure  # noqa: E402
from safe_marl.report.regimes import late_length  # noqa: E402
from safe_marl.report.runs import Run, ema, mean_band  # noqa: E402

LABELS = {"none": "Unsafe", "rasm": "RASM", "rsgsm": "RSGSM", "rgsm": "RGSM", "rsgsm_exact": "RSGSM (exact)",
          "rgsm_exact": "RGSM (exact)", "rgsm3": "RGSM^3", "dalal": "Safe (Dalal)", "joint": "Joint (learned)",
          "joint_analytic": "Joint (analytic)", "joint-analytic": "Joint (analytic)",
          "rasm-analytic": "RASM (analytic)", "rsgsm-analytic": "RSGSM (analytic)", "rgsm-analytic": "RGSM (analytic)"}


def label(setting: str, agents: int) -> str:
    if agents == 1 and setting == "rasm":
        return "Safe (Dalal)"
    return LABELS.get(setting, setting)


Curve = Callable[[Run], tuple[np.ndarray, np.ndarray]]


def _draw(ax, runs: list[Run], curve: Curve, name: str, smooth: bool = True, style: str = "-") -> None:
    pairs = [curve(r) for r in runs]
    pairs = [(x, ema(y) if smooth else y) for x, y in pairs if len(y)]
    if not pairs:
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, low, high = mean_band([y for _, y in pairs])
    x = pairs[0][0][: len(mean)]
    line, = ax.plot(x, mean, style, label=f"{name} (n={len(pairs)})")
    ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
    for xs, ys in pairs:  # every seed, thin: a band over bimodal seeds hides that no seed runs near the mean
        ax.plot(xs[: len(ys)], ys, style, color=line.get_color(), linewidth=0.5, alpha=0.35)


def _series(key: str, phase: str = "train") -> Curve:
    return lambda r: r.series(key, phase)


def _ranked(prefix: str, rank: int, phase: str = "train") -> Curve:
    def curve(run: Run):
        steps = run.series("train/updates" if phase == "train" else "eval/violations", phase)[0]
        return steps, run.ranked(prefix, phase)[rank]
    return curve


def _mean_over_agents(prefix: str, phase: str = "eval") -> Curve:
    def curve(run: Run):
        steps = run.series("eval/violations", phase)[0]  # eval_both's second evaluation shares the record
        return steps, np.nanmean(np.stack([run.series(f"{prefix}agent_{i}", phase)[1] for i in range(run.agents)]), 0)
    return curve


def _figure(path: Path, title: str, ylabel: str, draw) -> Path:
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    draw(ax)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return path


def draw_regimes(groups: dict[str, list[Run]], path: Path, title: str) -> Path:
    """One point per seed: the updates the run made against its late training episode length."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for (setting, runs), marker in zip(groups.items(), "osD^v<>"):
        ax.scatter([r.final("train/updates") for r in runs], [late_length(r) for r in runs], marker=marker,
                   alpha=0.75, label=f"{label(setting, runs[0].agents)} (n={len(runs)})")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("updates made (train/updates)")
    ax.set_ylabel("training episode length, last tenth")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return path


def draw_all(single: dict[str, list[Run]], two: dict[str, list[Run]], out: Path,
             evaluations: dict[str, str] | None = None) -> dict[str, Path]:
    """Write every figure as PNG under ``out``; return ``{figure id: path}``.

    ``evaluations``: metric prefix -> caption of the evaluation figures to draw (``{"eval": ""}``; a run with
    ``train.eval_both`` adds ``eval_fresh`` or ``eval_frozen_target``, whose figure ids end in that semantics).
    """
    out.mkdir(parents=True, exist_ok=True)
    figs: dict[str, Path] = {}

    def lines(groups, curve, settings=None, per_agent=False):
        def draw(ax):
            for setting, runs in groups.items():
                if settings is None or setting in settings:
                    if per_agent:
                        for rank, style in ((0, "-"), (1, "--")):
                            if runs[0].agents > rank:
                                _draw(ax, runs, curve(rank), f"{label(setting, runs[0].agents)} "
                                      f"{'leader' if rank == 0 else 'rival (R)'}", style=style)
                    else:
                        _draw(ax, runs, curve, label(setting, runs[0].agents))
        return draw

    reward = "mean episodic reward"
    specs = [
        ("fig4_1", single, "Fig. 4.1: mean episodic reward, single agent", reward,
         lines(single, _series("train/episode_reward/agent_0"))),
        ("fig4_2", single, "Fig. 4.2: mean episode length, single agent", "mean episode length",
         lines(single, _series("train/episode_length"))),
        ("fig4_3", two, "Fig. 4.3: mean episode length, two agents", "mean episode length",
         lines(two, _series("train/episode_length"))),
        ("fig4_4", two, "Fig. 4.4: mean episodic reward, RASM and Unsafe", reward,
         lines(two, lambda rank: _ranked("train/episode_reward/", rank), {"none", "rasm"}, per_agent=True)),
        ("fig4_5", two, "Fig. 4.5: mean episodic reward, RSGSM and Unsafe", reward,
         lines(two, lambda rank: _ranked("train/episode_reward/", rank), {"none", "rsgsm"}, per_agent=True)),
        *((f"fig4_6{prefix.removeprefix('eval')}", two, f"Fig. 4.6: mean action magnitude (evaluation{caption}), "
           "two agents", "mean |a_d| per step", lines(two, _mean_over_agents(f"{prefix}/action_abs_mean/")))
          for prefix, caption in (evaluations or {"eval": ""}).items()),  # the thesis's metric (DESIGN §6 row 16)
        ("fig4_7", two, "Fig. 4.7: actor loss of the leading agent (agent 1)", "actor loss",
         lines(two, _ranked("train/actor_loss/", 0))),
        ("fig4_8", two, "Fig. 4.8: actor loss of the rival agent (agent 2)", "actor loss",
         lines(two, _ranked("train/actor_loss/", 1))),
        ("violations_single", single, "Training-time violations, single agent (cumulative agent-steps)",
         "violating agent-steps", lines(single, _series("train/violations_cumulative"))),
        ("violations_two", two, "Training-time violations, two agents (cumulative agent-steps)",
         "violating agent-steps", lines(two, _series("train/violations_cumulative"))),
        ("failures_two", two, "Hard failures during training, two agents (cumulative)", "episodes ended by a failure",
         lines(two, _series("train/failures"))),
    ]
    for key, groups, title, ylabel, draw in specs:
        if groups:
            figs[key] = _figure(out / f"{key}.png", title, ylabel, draw)
    for key, groups, who in (("regimes_single", single, "single agent"), ("regimes_two", two, "two agents")):
        if groups:
            figs[key] = draw_regimes(groups, out / f"{key}.png", f"Regimes, {who}: one point per seed")
    return figs
