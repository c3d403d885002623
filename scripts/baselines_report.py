"""The baselines page (issue 24): Lagrangian learners against the safety layers, from run folders.

    python scripts/baselines_report.py multirun/reproduce/<code>/baselines_two multirun/reproduce/<code>/baselines \
        <thesis_two's Unsafe run folders> --out docs/results

Writes ``<out>/baselines.md`` and ``<out>/figures/baselines_*.png``. Reads only JSON (``run.json``,
``metrics.jsonl``, ``timing.json``). Unfinished runs are left out and listed; two runs of one (agents, setting,
seed) are refused.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from safe_marl.cli import one_line_warnings, user_errors_exit
from safe_marl.report import find_runs
from safe_marl.report.baselines import setting_label, write_baselines_report
from safe_marl.report.provenance import gather, stamp
from safe_marl.report.markdown import read_notes, remove_partial_pages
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
    check_one_per_cell(runs, setting_label)
    command = ("python scripts/baselines_report.py " + " ".join(shlex.quote(r) for r in args.runs)
               + f" --out {args.out}")
    if args.notes_file is not None:
        command += f" --notes-file {shlex.quote(str(args.notes_file))}"
    remove_partial_pages(args.out)
    page = write_baselines_report(args.out / "baselines.md", runs, left_out, command, notes)
    stamp(page, gather(r.path for r in runs), command)
    print(f"{len(runs)} runs -> {page}")
    return page


if __name__ == "__main__":
    main(sys.argv[1:])
