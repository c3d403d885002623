"""The markdown report: claims table with the numbers behind each verdict, per-seed tables, figures."""

from __future__ import annotations

import math
from pathlib import Path

from safe_marl.report.claims import Claim, deep_violation_share
from safe_marl.report.figures import label
from safe_marl.report.runs import Run


def mean_of(values: list[float]) -> float:
    """Mean of the non-NaN values (NaN if none)."""
    values = [v for v in values if not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else math.nan


def pct(x: float) -> str:
    """A share as a percentage, ``–`` for NaN."""
    return "–" if math.isnan(x) else f"{x:.2%}"


def fmt(x: float | None) -> str:
    """Four significant digits, ``–`` for NaN or None."""
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


def write_report(path: Path, claims: list[Claim], groups: dict[tuple[int, str], list[Run]], figures: dict[str, Path],
                 command: str, notes: str = "") -> Path:
    """Write ``path`` (markdown) and return it."""
    lines = ["# Reproduction of the thesis's claims", "", f"Regenerate: `{command}`", ""]
    if notes:
        lines += [notes, ""]
    lines += ["## Runs", "", "| agents | setting | seeds | last evaluation's episode reward per agent, per seed |",
              "|---|---|---|---|"]
    for (agents, setting), runs in groups.items():
        finals = [" / ".join(fmt(r.final(f"eval/episode_reward/agent_{i}")) for i in range(agents)) for r in runs]
        lines.append(f"| {agents} | {label(setting, agents)} | {', '.join(str(r.seed) for r in runs)} | "
                     f"{'; '.join(finals)} |")
    lines += ["", "## Safety while training", "",
              "| agents | setting | seeds | hard failures per run (per seed) | agent-steps with a signal > 1e-3 | "
              "deepest signal | infeasible corrections | last eval reward (mean over agents and seeds) |",
              "|---|---|---|---|---|---|---|---|"]
    for (agents, setting), runs in groups.items():
        failures = [r.final("train/failures") for r in runs]
        share = mean_of([deep_violation_share(r) for r in runs])
        depth = max((r.final("train/violation_depth_max") for r in runs), default=math.nan)
        infeasible = mean_of([r.final("safety/infeasible") for r in runs])
        reward = mean_of([r.final(f"eval/episode_reward/agent_{i}") for r in runs for i in range(agents)])
        lines.append(f"| {agents} | {label(setting, agents)} | {len(runs)} | {fmt(mean_of(failures))} "
                     f"({', '.join(fmt(f) for f in failures)}) | {pct(share)} | {fmt(depth)} | "
                     f"{fmt(infeasible)} | {fmt(reward)} |")
    lines += ["", "## Claims", "", "| claim | verdict | numbers |", "|---|---|---|"]
    for c in claims:
        lines.append(f"| **{c.key}** {c.text} | **{c.verdict}** | {c.summary} |")
    for c in claims:
        if not c.per_seed:
            continue
        keys = sorted({k for row in c.per_seed.values() for k in row})
        lines += ["", f"### {c.key} per seed", "", "| seed | " + " | ".join(keys) + " |",
                  "|---" * (len(keys) + 1) + "|"]
        for seed, row in sorted(c.per_seed.items()):
            lines.append(f"| {seed} | " + " | ".join(fmt(row.get(k)) for k in keys) + " |")
    lines += ["", "## Figures", ""]
    for key, fig in figures.items():
        lines += [f"![{key}]({fig.relative_to(path.parent).as_posix()})", ""]
    path.write_text("\n".join(lines) + "\n")
    return path
