"""Reports: summary tables, the leaderboard and score regression checks over evaluation outputs.

``tables``: ``summary_table`` / ``family_breakdown`` / ``write_summary`` of one run's report.csv;
``leaderboard``: ``leaderboard`` / ``write_leaderboard`` / ``leaderboard_main`` (``simdrive leaderboard``);
``regress``: ``compare`` / ``regress_main`` (``simdrive regress``). The function ``leaderboard`` is
not re-exported here (it would hide the submodule of the same name): import it from
``simdrive.report.leaderboard``.
"""

from .leaderboard import LEADERBOARD_COLUMNS, leaderboard_main, write_leaderboard
from .regress import Difference, compare, regress_main
from .tables import ReportError, family_breakdown, read_report, summary_table, write_summary

__all__ = [
    "LEADERBOARD_COLUMNS",
    "Difference",
    "ReportError",
    "compare",
    "family_breakdown",
    "leaderboard_main",
    "read_report",
    "regress_main",
    "summary_table",
    "write_leaderboard",
    "write_summary",
]
