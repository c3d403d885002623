"""The markdown report: claims table with the numbers behind each verdict, per-seed tables, figures.

:func:`write_report` writes the report of one protocol variant; :func:`write_protocol_report` the report over
several (the text's protocol, its code's, and ablations that flip one family of rows): claims side by side, the
ablation tables, the constraint models' quality, the runs' cost, then the full section of each base protocol.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from safe_marl.diskio import remove_stale_tmp, write_text_atomic
from safe_marl.report.claims import EVIDENCE, Claim, deep_violation_share
from safe_marl.report.figures import label
from safe_marl.report.protocols import ablation_table, drivers, side_by_side
from safe_marl.report.quality import quality_table
from safe_marl.report.regimes import regime_table
from safe_marl.report.runs import Run
from safe_marl.report.walltime import wall_time_table

Groups = dict[tuple[int, str], list[Run]]


# The evaluation semantics (train.eval_observation, DESIGN §6 row 19) as the report names them.
EVALUATIONS = {"fresh": "fresh-observation evaluation", "frozen_target": "frozen-target evaluation, as the code"}


@dataclass
class Variant:
    """One protocol variant's claims, runs by ``(agents, setting)`` and figures (``{}``: not drawn).

    ``evaluation`` is the semantics of its runs' own evaluation (``eval/...``); ``other_evaluations`` the claims
    under the other one where its runs measured it too (``train.eval_both``: ``{"frozen_target": claims}``);
    ``ablation_claims`` (and ``ablation_others``, under the other evaluations) its claims on the seeds its
    ablation's flips ran, ``ablation_seeds`` (``None``: the same seeds).
    """

    claims: list[Claim]
    groups: Groups
    figures: dict[str, Path] = field(default_factory=dict)
    evaluation: str = "fresh"
    other_evaluations: dict[str, list[Claim]] = field(default_factory=dict)
    ablation_claims: list[Claim] | None = None
    ablation_others: dict[str, list[Claim]] = field(default_factory=dict)
    ablation_seeds: tuple[int, ...] = ()


def read_notes(path: Path | None) -> str:
    """The text of a ``--notes-file`` (``""`` for ``None``); a missing file is a one-line error."""
    if path is None:
        return ""
    if not path.is_file():
        raise FileNotFoundError(f"--notes-file {str(path)!r} is not a file")
    return path.read_text().strip()


def mean_of(values: list[float]) -> float:
    values = [v for v in values if not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else math.nan


def pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.2%}"


def fmt(x: float) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


def runs_table(groups: Groups) -> list[str]:
    lines = ["| agents | setting | seeds | last evaluation's episode reward per agent, per seed |", "|---|---|---|---|"]
    for (agents, setting), runs in groups.items():
        finals = [" / ".join(fmt(r.final(f"eval/episode_reward/agent_{i}")) for i in range(agents)) for r in runs]
        lines.append(f"| {agents} | {label(setting, agents)} | {', '.join(str(r.seed) for r in runs)} | "
                     f"{'; '.join(finals)} |")
    return lines


def safety_table(variants: dict[str, Groups]) -> list[str]:
    """Failures, violations by depth, infeasible corrections and reward per group; a variant column when several."""
    named = len(variants) > 1
    head = ("| agents | setting | seeds | hard failures per run (per seed) | agent-steps with a signal > 1e-3 | "
            "deepest signal | infeasible corrections | last eval reward (mean over agents and seeds) |")
    lines = [("| variant " if named else "") + head, "|---" * (8 + named) + "|"]
    for name, groups in variants.items():
        for (agents, setting), runs in groups.items():
            failures = [r.final("train/failures") for r in runs]
            share = mean_of([deep_violation_share(r) for r in runs])
            depth = max((r.final("train/violation_depth_max") for r in runs), default=math.nan)
            infeasible = mean_of([r.final("safety/infeasible") for r in runs])
            reward = mean_of([r.final(f"eval/episode_reward/agent_{i}") for r in runs for i in range(agents)])
            lines.append((f"| {name} " if named else "") +
                         f"| {agents} | {label(setting, agents)} | {len(runs)} | {fmt(mean_of(failures))} "
                         f"({', '.join(fmt(f) for f in failures)}) | {pct(share)} | {fmt(depth)} | "
                         f"{fmt(infeasible)} | {fmt(reward)} |")
    return lines


def claims_sections(claims: list[Claim], level: str = "###") -> list[str]:
    lines = ["| claim | verdict | numbers |", "|---|---|---|"]
    for c in claims:
        lines.append(f"| **{c.key}** {c.text} | **{c.verdict}** | {c.summary} |")
    for c in claims:
        if not c.per_seed:
            continue
        keys = sorted({k for row in c.per_seed.values() for k in row})
        lines += ["", f"{level} {c.key} per seed", "", "| seed | " + " | ".join(keys) + " |",
                  "|---" * (len(keys) + 1) + "|"]
        for seed, row in sorted(c.per_seed.items()):
            lines.append(f"| {seed} | " + " | ".join(fmt(row.get(k)) for k in keys) + " |")
    return lines


def figure_lines(figures: dict[str, Path], report: Path) -> list[str]:
    lines = []
    for key, fig in figures.items():
        lines += [f"![{key}]({fig.relative_to(report.parent).as_posix()})", ""]
    return lines


def used_section(used: Sequence[str]) -> list[str]:
    """The ``## Runs used`` section from :func:`~safe_marl.report.runs.used_runs_lines` (nothing without lines)."""
    return ["## Runs used", "", *used, ""] if used else []


def remove_partial_pages(out: Path) -> None:
    """Remove the temporary pages and figures that a report killed mid-write left under ``out``, with a warning
    each (a failed write removes its own)."""
    remove_stale_tmp(out, ("*.md", "*.png"), recursive=True)


def write_report(path: Path, claims: list[Claim], groups: Groups, figures: dict[str, Path],
                 command: str, notes: str = "", used: Sequence[str] = ()) -> Path:
    """Write ``path`` (markdown) for the runs of one protocol variant and return it.

    ``used``: the lines saying which runs the report used and their protocol length, and which it left out.
    """
    lines = ["# Reproduction of the thesis's claims", "", f"Regenerate: `{command}`", ""]
    if notes:
        lines += [notes, ""]
    lines += used_section(used)
    lines += ["## Runs", "", *runs_table(groups), "", "## Safety while training", "", *safety_table({"": groups}), ""]
    quality = quality_table({"–": groups}, label)
    if quality:
        lines += ["## Constraint-model quality after pre-training", "", *quality, ""]
    lines += ["## Claims", "", *claims_sections(claims), "", "## Figures", "", *figure_lines(figures, path)]
    write_text_atomic(path, "\n".join(lines) + "\n", "the report page")
    return path


def write_protocol_report(path: Path, variants: dict[str, Variant], command: str, notes: str = "",
                          bases: tuple[str, ...] = ("text", "code"), used: Sequence[str] = ()) -> Path:
    """Write ``path`` (markdown) over several protocol variants and return it.

    Args:
        variants: variant name (:func:`~safe_marl.report.protocols.variant`) -> its claims, runs and figures.
        bases: the base protocols, which get a full section each (runs, claims, per-seed numbers, figures).
        used: as :func:`write_report`'s.
    """
    claims = {name: v.claims for name, v in variants.items()}
    columns, headers = [], {}
    for base in (b for b in bases if b in variants):
        v = variants[base]
        columns.append(base)
        headers[base] = f"protocol={base}" + (f", {EVALUATIONS[v.evaluation]}" if v.other_evaluations else "")
        for other, other_claims in v.other_evaluations.items():
            key = f"{base} [{other}]"  # not a variant name, so no ablation row
            columns.append(key)
            claims[key], headers[key] = other_claims, f"protocol={base}, {EVALUATIONS[other]}"
    lines = ["# Reproduction of the thesis's claims: the thesis text's protocol and its original code's", "",
             f"Regenerate: `{command}`", ""]
    if notes:
        lines += [notes, ""]
    lines += used_section(used)
    table = side_by_side(claims, tuple(columns), headers)
    if table:
        lines += ["## The claims under both protocols", "",
                  "Each cell: the verdict and the number behind it (means over seeds; the per-seed numbers are in "
                  "each protocol's section below). `rests on` says which numbers decide the verdict: only the "
                  "evaluation's change with the evaluation's semantics (DESIGN §6 rows 19 and 21).", "", *table, ""]
    for base, other in (("code", "text"), ("text", "code")):
        if base not in variants:
            continue
        v = variants[base]
        others = {}  # the claims that read evaluations under each semantics, where a row measured it
        for semantics in (v.evaluation, *v.other_evaluations) if v.other_evaluations else ():
            by = {name: w.claims if w.evaluation == semantics else w.other_evaluations[semantics]
                  for name, w in variants.items() if w.evaluation == semantics or semantics in w.other_evaluations}
            on_seeds = v.ablation_claims if semantics == v.evaluation else v.ablation_others.get(semantics)
            others[EVALUATIONS[semantics]] = {**by, base: on_seeds or by[base]}
        ablation = ablation_table(claims, base, v.ablation_claims, others)
        if not ablation:
            continue
        subset = (f" The base row `{base}` is measured on seeds {', '.join(map(str, v.ablation_seeds))}, the seeds the "
                  f"flips ran, of its {len({r.seed for runs in v.groups.values() for r in runs})}."
                  if v.ablation_claims is not None else "")
        lines += [f"## Ablation: protocol={base} with one family of rows set to the {other}'s", "",
                  f"`rows` are the rows of DESIGN §6 (docs/design.md) that the flipped family holds.{subset}", "",
                  *ablation, "", f"### What drives each claim (from protocol={base})", "",
                  *drivers(claims, base, v.ablation_claims), ""]
    regimes = regime_table({name: v.groups for name, v in variants.items()}, label)
    if regimes:
        lines += ["## Regimes: seeds by outcome, every variant", "",
                  "In a seed the agents either learn to stay in the arena or never do, so means over seeds mix two "
                  "regimes. A run *stays in* when its training episodes over the last tenth of training last more "
                  "than half of `env.max_steps` on average. Lengths are interquartile means over seeds with 95% "
                  "percentile-bootstrap intervals (2000 resamples). The last column counts the seeds whose last "
                  "evaluation ran every episode to `env.max_steps`, under each evaluation the runs logged (`eval`: "
                  "their own; `eval_fresh`: fresh observations beside the code's frozen target).", "", *regimes, ""]
    lines += ["## Safety while training, every variant", "",
              *safety_table({name: v.groups for name, v in variants.items()}), ""]
    quality = quality_table({name: v.groups for name, v in variants.items()}, label)
    if quality:
        lines += ["## Constraint-model quality after pre-training", "",
                  "Against the arena's exact gradients on fresh uniform-random transitions (safe_marl.safety.quality);"
                  " a head has converged when its sign accuracy is >= 0.99 and its cosine >= 0.95. MSEs are summed "
                  "over the signals.", "", *quality, ""]
    walls = wall_time_table({name: [r for runs in v.groups.values() for r in runs] for name, v in variants.items()})
    if walls:
        lines += ["## What the runs cost", "", *walls, ""]
    for base in bases:
        if base not in variants:
            continue
        v = variants[base]
        lines += [f"## protocol={base}", "", "### Runs", "", *runs_table(v.groups), "", "### Claims", "",
                  *claims_sections(v.claims, "####"), ""]
        for other, other_claims in v.other_evaluations.items():  # the claims that read evaluations
            shown = [c for c in other_claims if "evaluation" in EVIDENCE.get(c.key, "")]
            lines += [f"### Claims that read evaluations, under the {EVALUATIONS[other]}", "",
                      *claims_sections(shown, "####"), ""]
        if v.figures:
            lines += ["### Figures", "", *figure_lines(v.figures, path)]
    write_text_atomic(path, "\n".join(lines) + "\n", "the report page")
    return path
