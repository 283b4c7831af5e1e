"""The alpha samples of a `blended_matched` arm, measured on a pilot or calibration study:
the alpha' = alpha (1 - phi(s)) that PSN applied (Algorithm 1, line 13), one value per recorded
tick of the study's PSN trials (completed, neither they nor their participant excluded), and
`n` quantiles of that distribution from 0 to 1 as the protocol's
`assist.blended_matched.alpha_samples` (`psnlab matched-alpha`; docs/psn.md, "Matched
assistance"). Quantiles at equal steps, drawn uniformly, reproduce the distribution in a
page of YAML whatever the pilot's length."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from server.storage import repo
from server.storage.models import Study

DEFAULT_QUANTILES = 21  # every 5 %
DECIMALS = 3


class NoPsnAlpha(LookupError):
    """The study is unknown or has no PSN tick to measure: the message says which."""


@dataclass(frozen=True)
class MatchedAlpha:
    study_id: int
    n_trials: int
    n_ticks: int
    mean: float
    levels: tuple[float, ...]  # the quantile levels, 0 .. 1
    samples: tuple[float, ...]  # the quantiles, rounded to DECIMALS

    def snippet(self) -> str:
        """The summary as a YAML comment, then the protocol section to paste."""
        return (
            f"# study {self.study_id}: PSN's applied alpha' over {self.n_ticks} ticks of "
            f"{self.n_trials} trial(s): mean {self.mean:.3f}; alpha_samples = its "
            f"{describe_levels(len(self.samples))}\n" + yaml_snippet(self.samples)
        )


def describe_levels(n: int) -> str:
    return f"{n} quantiles at 0, {1.0 / (n - 1):.4g}, ..., 1"


def yaml_snippet(samples: tuple[float, ...]) -> str:
    """The protocol section `assist.blended_matched.alpha_samples`."""
    values = ", ".join(repr(v) for v in samples)
    return f"assist:\n  blended_matched:\n    alpha_samples: [{values}]\n"


def quantile_samples(alphas: np.ndarray, n: int = DEFAULT_QUANTILES) -> tuple[float, ...]:
    """`n` quantiles (levels 0 .. 1, equal steps) of `alphas`, rounded to DECIMALS."""
    if n < 2:
        raise ValueError("at least 2 quantiles (0 and 1)")
    qs = np.quantile(np.asarray(alphas, float), np.linspace(0.0, 1.0, n))
    return tuple(round(float(np.clip(q, 0.0, 1.0)), DECIMALS) for q in qs)


def psn_alphas(session: Session, study_id: int) -> tuple[int, np.ndarray]:
    """(the number of PSN trials, their samples' alpha), of the trials that count."""
    study = session.get(Study, study_id)
    if study is None:
        raise NoPsnAlpha(f"no study {study_id}")
    trials = repo.calibration_trials(session, study_id, study.task)  # the ones that count
    ids = [t.id for t in trials if t.assistance == "psn"]
    alphas = np.asarray(repo.sample_values(session, ids, "alpha"), float)
    return len(ids), alphas[np.isfinite(alphas)]


def measure(session: Session, study_id: int, n: int = DEFAULT_QUANTILES) -> MatchedAlpha:
    n_trials, alphas = psn_alphas(session, study_id)
    if alphas.size == 0:
        raise NoPsnAlpha(
            f"study {study_id} has no recorded tick of a completed, non-excluded PSN trial "
            "to measure alpha' from"
        )
    return MatchedAlpha(
        study_id=study_id,
        n_trials=n_trials,
        n_ticks=int(alphas.size),
        mean=float(alphas.mean()),
        levels=tuple(float(q) for q in np.linspace(0.0, 1.0, n)),
        samples=quantile_samples(alphas, n),
    )
