"""PSN Lab analysis: load a study, learning gains and safety, Welch's t-tests, the paper's
figures and the HTML report (Section 5 of the paper)."""

from analysis.dataset import StudyData, load

__all__ = ["StudyData", "load"]
