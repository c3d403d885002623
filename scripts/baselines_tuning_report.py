"""The tuning page of the fair Lagrangian baseline (issue 32): the horizon probe, the grid, the selection rule and
the frozen winner, from run folders.

    python scripts/baselines_tuning_report.py multirun/reproduce/full/baselines_probe \
        multirun/reproduce/full/baselines_grid --out docs/results

Writes ``<out>/baselines_tuning.md`` and ``<out>/figures/baselines_{probe,grid}.png``. Reads only JSON
(``run.json``, ``metrics.jsonl``, ``timing.json``); a run's study (``run.json``) says whether it is the probe's or
the grid's. Unfinished runs are left out and listed.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from safe_marl.cli import one_line_warnings, user_errors_exit
from safe_marl.report import find_runs
from safe_marl.report.baselines_tuning import write_tuning_report
from safe_marl.report.fair_baselines import is_lagrangian
from safe_marl.report.markdown import read_notes, remove_partial_pages
from safe_marl.report.provenance import gather, stamp
from safe_marl.report.runs import finished_runs

DEFAULT_OUT = Path("outputs/report")
STUDIES = ("baselines_probe", "baselines_grid")


@user_errors_exit
def main(argv: list[str] | None = None) -> Path:
    one_line_warnings()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories, or folders above them")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help=f"where baselines_tuning.md and figures/ go (default: {DEFAULT_OUT})")
    parser.add_argument("--notes-file", type=Path, help="a markdown file whose text goes to the page's head")
    args = parser.parse_args(argv)
    notes = read_notes(args.notes_file)  # a missing file fails before anything is written
    runs, left_out = finished_runs(find_runs(args.runs))
    other = [str(r.path) for r in runs if r.info.get("study") not in STUDIES or not is_lagrangian(r)]
    if other:
        raise ValueError(f"not a Lagrangian run of {' or '.join(STUDIES)}: {', '.join(other[:3])}"
                         f"{' ...' if len(other) > 3 else ''}; pass the probe's and the grid's run folders only")
    probe = [r for r in runs if r.info["study"] == STUDIES[0]]
    grid = [r for r in runs if r.info["study"] == STUDIES[1]]
    command = ("python scripts/baselines_tuning_report.py " + " ".join(shlex.quote(r) for r in args.runs)
               + f" --out {args.out}")
    if args.notes_file is not None:
        command += f" --notes-file {shlex.quote(str(args.notes_file))}"
    remove_partial_pages(args.out)
    page = write_tuning_report(args.out / "baselines_tuning.md", probe, grid, left_out, command, notes)
    stamp(page, gather(r.path for r in runs), command)
    print(f"{len(runs)} runs -> {page}")
    return page


if __name__ == "__main__":
    main()
