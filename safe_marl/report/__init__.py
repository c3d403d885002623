"""Reports over runs: the thesis's figures over seeds and verdicts on its claims C1-C6."""

from safe_marl.report.claims import FAILS, HOLDS, MIXED, Claim, all_claims
from safe_marl.report.figures import draw_all
from safe_marl.report.markdown import write_report
from safe_marl.report.runs import Run, ema, find_runs, group, mean_band

__all__ = ["FAILS", "HOLDS", "MIXED", "Claim", "Run", "all_claims", "draw_all", "ema", "find_runs", "group",
           "mean_band", "write_report"]
