"""``python -m trainer report``: the paper's analysis figures (Fig. 7-12, A.1-A.5) from run
folders, Optuna studies and a model's decisions, as PNG + CSV with an index.html."""

from trainer.report.build import ReportRequest, build_report
from trainer.report.sources import ReportError

__all__ = ["ReportError", "ReportRequest", "build_report"]
