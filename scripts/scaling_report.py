"""The N-agent study's page (issue 10): a table and one figure over agent counts and safety layers, from run folders.

    python scripts/scaling_report.py multirun/scaling --out docs/results     # -> docs/results/scaling.md
    python scripts/scaling_report.py multirun/scaling multirun/scaling_analytic --out docs/results

Writes ``<out>/scaling.md`` and ``<out>/figures/scaling.png``. Reads only JSON (``run.json``, ``metrics.jsonl``,
``timing.json``). Two runs of the same (agents, setting, seed) are refused: pass the folders of one of them only.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from safe_marl.cli import one_line_warnings, user_errors_exit
from safe_marl.report import check_distinct, find_runs
from safe_marl.report.markdown import read_notes, remove_partial_pages
from safe_marl.report.provenance import gather, stamp
from safe_marl.report.scaling import draw_scaling, scaling_rows, write_scaling_report

DEFAULT_OUT = Path("outputs/report")


@user_errors_exit
def main(argv: list[str] | None = None) -> Path:
    one_line_warnings()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories, or folders above them (e.g. a multirun sweep)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where scaling.md and figures/ go "
                        f"(default: {DEFAULT_OUT})")
    parser.add_argument("--notes-file", type=Path, help="a markdown file whose text goes to the page's head; the "
                        "regenerate command names it")
    args = parser.parse_args(argv)
    notes = read_notes(args.notes_file)  # a missing file fails before anything is written
    runs = find_runs(args.runs)  # raises the one-line error before anything is written
    check_distinct(runs)
    remove_partial_pages(args.out)
    figure = draw_scaling(scaling_rows(runs), args.out / "figures" / "scaling.png")
    command = "python scripts/scaling_report.py " + " ".join(shlex.quote(r) for r in args.runs) + f" --out {args.out}"
    if args.notes_file is not None:
        command += f" --notes-file {shlex.quote(str(args.notes_file))}"
    report = write_scaling_report(args.out / "scaling.md", runs, figure, command, notes)
    stamp(report, gather(r.path for r in runs), command)
    print(f"{len(runs)} runs -> {report}, {figure}")
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
