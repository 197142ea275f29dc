"""Outlier gating of landmark readings: a chi-square test on each reading's innovation, and re-admission.

A reading z of landmark j with predicted reading zhat and innovation covariance S (2x2, the
reading's own block: the filter's uncertainty plus W) is gated - not used - when

    d2 = nu^T S^-1 nu > gate,   nu = z - zhat (bearing wrapped)

(2 DOF: a genuine reading of a consistent filter exceeds the default 25 with probability
e^(-25/2) = 3.7e-6, so on Gaussian data the gate practically never drops one, while the real
data's range glitches and misread bearings, tens of sigma away, are dropped).

The gate trusts the filter's covariance, and that is its danger: a filter that is wrong and
overconfident (it lost its pose while its covariance stayed small) sees every genuine reading as an
outlier, gates them all and never recovers. Hence re-admission: the gate counts the sightings gated
in a row (since the last reading it let through); when there are ``readmit`` of them and they are of
at least two landmarks, the last one is taken as evidence against the filter, not against the
reading, and is used after all, with the pose covariance first inflated by the smallest factor
alpha >= 1 that brings that reading to the gate:

    nu^T (S + (alpha - 1) Sx)^-1 nu = gate,   Sx = Hx P_xx Hx^T  (the pose's part of S)

Two landmarks, because real outliers come in bursts from one landmark (a partly hidden or
misread barcode gives several bad readings in a row, measured on MRCLAM: re-admitting a single
landmark's third gated sighting moved robot 3's localization from 0.20 m to 0.61 m ATE), while a
lost filter disagrees with every landmark it sees.
So the update pulls the pose as far as a reading on the gate's edge would, the covariance says how
wrong the filter was, and the next sightings pass the gate again. Scaling the pose block of a joint
covariance by alpha >= 1 adds the positive semi-definite (alpha - 1) P_xx, so P stays a covariance.
Why not inflate instead of gating at all: an isolated outlier would then corrupt the pose; why not
re-admit the reading without inflation: with a small P_xx the gain is small, and the filter would
stay lost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

OUTLIER_GATE = 25.0  # chi-square, 2 DOF: exceeded by a genuine Gaussian reading with probability 3.7e-6
READMIT = 5  # the 5th gated sighting in a row (of 2 landmarks or more) is used, the pose covariance inflated
ALPHA_MAX = 1e6  # the largest inflation of the pose covariance a re-admitted reading may ask for
GATE_HELP = ("outlier gate: a reading whose innovation's squared Mahalanobis distance exceeds this is not used "
             "(chi-square, 2 DOF; inf: no gate)")
READMIT_HELP = ("outlier gate: the k-th gated sighting in a row, of two landmarks or more, is used after all, the "
                "pose covariance inflated to fit it (a lost filter recovers; 0: never)")


def check_gate(gate: float, readmit: int) -> None:
    """ValueError unless ``gate`` > 0 (inf allowed) and ``readmit`` >= 0."""
    if not gate > 0 or readmit < 0:
        raise ValueError(f"outlier_gate must be > 0 and readmit >= 0, got {gate!r} and {readmit!r}")


def mahalanobis2(nu: np.ndarray, S: np.ndarray) -> np.ndarray:
    """nu_i^T S_i^-1 nu_i for nu (m, 2), S (m, 2, 2); 0 where S_i is singular (such a reading is not tested)."""
    nu, S = np.asarray(nu, dtype=float).reshape(-1, 2), np.asarray(S, dtype=float).reshape(-1, 2, 2)
    a, b, c = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    det = a * c - b * b
    ok = det > 0
    safe = np.where(ok, det, 1.0)
    d = (c * nu[:, 0] ** 2 - 2 * b * nu[:, 0] * nu[:, 1] + a * nu[:, 1] ** 2) / safe
    return np.where(ok, d, 0.0)


def inflation(nu: np.ndarray, S: np.ndarray, Sx: np.ndarray, gate: float) -> float:
    """The smallest alpha in [1, ALPHA_MAX] with nu^T (S + (alpha - 1) Sx)^-1 nu <= gate (ALPHA_MAX if none)."""
    nu, S, Sx = np.asarray(nu, float), np.asarray(S, float), np.asarray(Sx, float)

    def d2(alpha: float) -> float:
        return float(mahalanobis2(nu[None], (S + (alpha - 1.0) * Sx)[None])[0])

    if not math.isfinite(gate) or d2(1.0) <= gate:
        return 1.0
    if d2(ALPHA_MAX) > gate:
        return ALPHA_MAX
    lo, hi = 0.0, math.log(ALPHA_MAX)  # d2 decreases with alpha: bisect on log alpha
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        if d2(math.exp(mid)) > gate:
            lo = mid
        else:
            hi = mid
    return math.exp(hi)


@dataclass
class OutlierGate:
    """The per-filter gate state: the consecutive gated sightings of each landmark and the counts."""

    gate: float = OUTLIER_GATE
    readmit: int = READMIT
    streak: dict[int, int] = field(default_factory=dict)  # landmark -> its gated sightings since the last used reading
    gated: int = 0  # readings not used
    readmitted: int = 0  # readings used after readmit - 1 gated ones in a row (the pose inflated)

    def __post_init__(self) -> None:
        check_gate(self.gate, self.readmit)

    def screen(self, ids: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(use, readmitted): boolean masks over the readings of one step (``readmitted`` implies ``use``),
        taken in order and counted; ``d2`` their squared Mahalanobis distances."""
        use = ~(np.asarray(d2) > self.gate)  # NaN passes: an untestable reading is used as before
        back = np.zeros(use.shape, dtype=bool)
        if use.all():
            self.streak.clear()
            return use, back
        for k, (i, ok) in enumerate(zip(ids.tolist(), use.tolist(), strict=True)):
            if ok:
                self.streak.clear()
                continue
            self.streak[i] = self.streak.get(i, 0) + 1
            if self.readmit and sum(self.streak.values()) >= self.readmit and len(self.streak) >= 2:
                use[k] = back[k] = True
                self.streak.clear()
                self.readmitted += 1
            else:
                self.gated += 1
        return use, back

    def stats(self) -> dict[str, int]:
        return {"gated": self.gated, "readmitted": self.readmitted}
