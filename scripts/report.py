"""Figures 4.1-4.8 over seeds and a markdown report of the thesis's claims C1-C6, from run directories.

    python scripts/report.py multirun/thesis_single multirun/thesis_two --out docs/results
    python scripts/report.py multirun/my_sweep                  # -> outputs/report/ (not a committed folder)

Runs under several protocol variants (``protocol=text``, ``protocol=code`` and ablations that flip one family of
rows, as each run's ``run.json`` records) give one report over all of them: the claims side by side, the ablation
tables, the constraint models' quality and the runs' cost, then a full section with figures per base protocol.
Two runs of the same (variant, agents, setting, seed) are refused: pass the folders of one of them only. So are
runs of one variant with different protocol lengths (``train.epochs x train.steps_per_epoch`` in ``run.json``).
Unfinished runs (fewer epochs done than ``train.epochs``) are left out, with a warning and a line in the report,
which lists the runs it used and their protocol length.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from safe_marl.cli import one_line_warnings, user_errors_exit
from safe_marl.report import (Run, Variant, all_claims, by_variant, check_distinct, check_lengths, draw_all,
                              find_runs, finished_runs, group, used_runs_lines, variant, write_protocol_report,
                              write_report)
from safe_marl.report.protocols import evaluations
from safe_marl.report.provenance import gather, stamp
from safe_marl.report.markdown import read_notes, remove_partial_pages

DEFAULT_OUT = Path("outputs/report")
BASES = ("text", "code")  # the protocols that get a full section with figures


@user_errors_exit
def main(argv: list[str] | None = None) -> Path:
    one_line_warnings()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories, or folders above them (e.g. a multirun sweep)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"where report.md and figures/ go "
                        f"(default: {DEFAULT_OUT})")
    parser.add_argument("--notes", default="", help="free text for the report's head (e.g. the sweeps' wall time)")
    parser.add_argument("--notes-file", type=Path, help="a markdown file whose text goes to the report's head "
                        "(after --notes); the regenerate command names it")
    args = parser.parse_args(argv)
    runs, left_out = finished_runs(find_runs(args.runs))
    for line in left_out:
        print(f"warning: left out {line}", file=sys.stderr)
    check_distinct(runs, variant)
    check_lengths(runs, variant)
    notes = "\n\n".join(t for t in (args.notes, read_notes(args.notes_file)) if t)
    command = "python scripts/report.py " + " ".join(shlex.quote(r) for r in args.runs) + f" --out {args.out}"
    if args.notes_file is not None:
        command += f" --notes-file {shlex.quote(str(args.notes_file))}"
    remove_partial_pages(args.out)
    members = by_variant(runs)
    used = used_runs_lines(runs, left_out, variant if len(members) > 1 else None)
    if len(members) == 1:
        groups, single, two = split(runs)
        figures = draw_all(single, two, args.out / "figures")
        report = write_report(args.out / "report.md", all_claims(single, two), groups, figures, command, notes,
                              used)
        stamp(report, gather(r.path for r in runs), command)
        print(f"{len(runs)} runs, {len(figures)} figures -> {report}")
        for line in report.read_text().splitlines():
            if line.startswith("| **C"):
                print("  " + line.split("|")[1].strip().split("**")[1] + ": " + line.split("|")[2].strip().strip("*"))
        return report
    variants = {}
    for name, chosen in members.items():
        groups, single, two = split(chosen)
        own, others = evaluations(chosen)
        drawn = {"eval": f", {own}" if others else "", **{f"eval_{o}": f", {o}" for o in others}}
        figures = draw_all(single, two, args.out / "figures" / name, drawn) if name in BASES else {}
        variants[name] = Variant(all_claims(single, two), groups, figures, own,
                                 {o: all_claims(single, two, f"eval_{o}") for o in others})
    for base in BASES:
        ablation_seeds(variants, members, base)
    report = write_protocol_report(args.out / "report.md", variants, command, notes, BASES, used)
    stamp(report, gather(r.path for r in runs), command)
    print(f"{len(runs)} runs in {len(variants)} protocol variants -> {report}")
    for name, v in variants.items():
        verdicts = ", ".join(f"{c.key} {c.verdict}" for c in v.claims if not c.verdict.startswith("not measured"))
        print(f"  {name}: {verdicts or 'no claim measured'}")
    return report


def ablation_seeds(variants: dict[str, Variant], members: dict[str, list[Run]], base: str) -> None:
    """Where ``base`` ran more seeds than its ablation's flips, measure its ablation row on the flips' seeds."""
    flips = [name for name in members if name.startswith(base + ", ")]
    if base not in members or not flips:
        return
    seeds = {r.seed for name in flips for r in members[name]}
    if seeds >= {r.seed for r in members[base]}:
        return
    _, single, two = split([r for r in members[base] if r.seed in seeds])
    v = variants[base]
    v.ablation_claims, v.ablation_seeds = all_claims(single, two), tuple(sorted(seeds))
    v.ablation_others = {o: all_claims(single, two, f"eval_{o}") for o in v.other_evaluations}


def split(runs: list[Run]) -> tuple[dict, dict, dict]:
    """Runs by (agents, setting), and the single- and two-agent groups by setting."""
    groups = group(runs)
    return (groups, {s: r for (a, s), r in groups.items() if a == 1},
            {s: r for (a, s), r in groups.items() if a == 2})


if __name__ == "__main__":
    main(sys.argv[1:])
