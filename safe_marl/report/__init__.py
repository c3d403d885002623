"""Reports over runs: the thesis's figures over seeds and verdicts on its claims C1-C6."""

from safe_marl.report.claims import FAILS, HOLDS, MIXED, Claim, all_claims
from safe_marl.report.figures import draw_all
from safe_marl.report.markdown import Variant, write_protocol_report, write_report
from safe_marl.report.protocols import (FAMILIES, ablation_table, by_variant, claims_by_variant, drivers, side_by_side,
                                       variant)
from safe_marl.report.runs import (Run, check_distinct, check_lengths, ema, find_runs, finished_runs, group,
                                   length_text, mean_band, used_runs_lines)

__all__ = ["FAILS", "FAMILIES", "HOLDS", "MIXED", "Claim", "Run", "Variant", "ablation_table", "all_claims",
           "by_variant", "check_distinct", "check_lengths", "claims_by_variant", "draw_all", "drivers", "ema",
           "find_runs", "finished_runs", "group", "length_text", "mean_band", "side_by_side", "used_runs_lines",
           "variant", "write_protocol_report", "write_report"]
