"""The markdown report: claims table with the numbers behind each verdict, per-seed tables, figures."""

from __future__ import annotations

import math
from pathlib import Path

from safe_marl.report.claims import Claim, deep_violation_share
from safe_marl.report.figures import label
from safe_marl.report.runs import Run


def _mean(values: list[float]) -> float:
    values = [v for v in values if not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else math.nan


def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.2%}"


def _fmt(x: float) -> str:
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
        finals = [" / ".join(_fmt(r.final(f"eval/episode_reward/agent_{i}")) for i in range(agents)) for r in runs]
        lines.append(f"| {agents} | {label(setting, agents)} | {', '.join(str(r.seed) for r in runs)} | "
                     f"{'; '.join(finals)} |")
    lines += ["", "## Safety while training", "",
              "| agents | setting | seeds | hard failures per run (per seed) | agent-steps with a signal > 1e-3 | "
              "deepest signal | infeasible corrections | last eval reward (mean over agents and seeds) |",
              "|---|---|---|---|---|---|---|---|"]
    for (agents, setting), runs in groups.items():
        failures = [r.final("train/failures") for r in runs]
        share = _mean([deep_violation_share(r) for r in runs])
        depth = max((r.final("train/violation_depth_max") for r in runs), default=math.nan)
        infeasible = _mean([r.final("safety/infeasible") for r in runs])
        reward = _mean([r.final(f"eval/episode_reward/agent_{i}") for r in runs for i in range(agents)])
        lines.append(f"| {agents} | {label(setting, agents)} | {len(runs)} | {_fmt(_mean(failures))} "
                     f"({', '.join(_fmt(f) for f in failures)}) | {_pct(share)} | {_fmt(depth)} | "
                     f"{_fmt(infeasible)} | {_fmt(reward)} |")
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
            lines.append(f"| {seed} | " + " | ".join(_fmt(row.get(k)) for k in keys) + " |")
    lines += ["", "## Figures", ""]
    for key, fig in figures.items():
        lines += [f"![{key}]({fig.relative_to(path.parent).as_posix()})", ""]
    path.write_text("\n".join(lines) + "\n")
    return path
