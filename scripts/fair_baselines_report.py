"""The fair baseline study's page (issue 32): Lagrangian learners against the safety layers on one shared base
learner, every failure counted, from run folders.

    python scripts/fair_baselines_report.py multirun/reproduce/full/baselines_v2 --out docs/results

Writes ``<out>/baselines.md`` and ``<out>/figures/baselines_v2_*.png``. Reads only JSON (``run.json``,
``metrics.jsonl``, ``timing.json``, ``pretrain.json``). Unfinished runs are left out and listed; two runs of one
(agents, setting, seed) are refused.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from safe_marl.cli import one_line_warnings, user_errors_exit
from safe_marl.report import find_runs
from safe_marl.report.fair_study import label, write_study_report
from safe_marl.report.markdown import read_notes, remove_partial_pages
from safe_marl.report.provenance import gather, stamp
from safe_marl.report.runs import check_lengths, check_one_per_cell, finished_runs

DEFAULT_OUT = Path("outputs/report")


@user_errors_exit
def main(argv: list[str] | None = None) -> Path:
    one_line_warnings()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories, or folders above them")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"where baselines.md and figures/ go "
                        f"(default: {DEFAULT_OUT})")
    parser.add_argument("--notes-file", type=Path, help="a markdown file whose text goes to the page's head")
    args = parser.parse_args(argv)
    notes = read_notes(args.notes_file)  # a missing file fails before anything is written
    runs, left_out = finished_runs(find_runs(args.runs))
    check_lengths(runs)
    check_one_per_cell(runs, label)
    untracked = [str(r.path) for r in runs
                 if not any("train/episode_cost_indicator/agent_0" in rec for rec in r.records)]
    if untracked:
        raise ValueError(f"runs without their cost units (train.cost_units=false): {', '.join(untracked[:3])}; "
                         "this page reads runs of +base_learner=shared")
    command = ("python scripts/fair_baselines_report.py " + " ".join(shlex.quote(r) for r in args.runs)
               + f" --out {args.out}")
    if args.notes_file is not None:
        command += f" --notes-file {shlex.quote(str(args.notes_file))}"
    remove_partial_pages(args.out)
    page = write_study_report(args.out / "baselines.md", runs, left_out, command, notes)
    stamp(page, gather(r.path for r in runs), command)
    print(f"{len(runs)} runs -> {page}")
    return page


if __name__ == "__main__":
    main()
