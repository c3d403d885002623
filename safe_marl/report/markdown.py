"""The markdown report: claims table with the numbers behind each verdict, per-seed tables, figures."""

from __future__ import annotations

import math
from pathlib import Path

from safe_marl.report.claims import Claim
from safe_marl.report.figures import label
from safe_marl.report.runs import Run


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
