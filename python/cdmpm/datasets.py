"""Built-in measured data."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np

__all__ = ["MeasuredProfile", "reel_moisture_profile"]


@dataclass(frozen=True)
class MeasuredProfile:
    """A measured CD profile.

    Attributes
    ----------
    values : ndarray of shape (n_bins,)
        The on-sheet part of the profile (off-sheet bins removed).
    bin_width : float
        Width of one bin in mm.
    units : str
    source : str
    """

    values: np.ndarray
    bin_width: float
    units: str
    source: str

    def resample(self, n_bins: int) -> np.ndarray:
        """The profile resampled by cell averages onto ``n_bins`` equal bins spanning the same sheet width."""
        n_bins = int(n_bins)
        if n_bins < 1:
            raise ValueError(f"n_bins must be >= 1, got {n_bins}")
        edges = np.linspace(0.0, 1.0, self.values.size + 1)
        cumulative = np.concatenate([[0.0], np.cumsum(self.values)]) / self.values.size
        return np.diff(np.interp(np.linspace(0.0, 1.0, n_bins + 1), edges, cumulative)) * n_bins


def reel_moisture_profile() -> MeasuredProfile:
    """A real reel-moisture profile (percent): 450 on-sheet bins of 15 mm.

    From a public QCS 4.0 CD performance-prediction data set (``cdMeasurements.json``, ``initialProfile``); the
    file holds 466 bins of which 9..458 (0-based, inclusive) are on the sheet.
    """
    text = resources.files("cdmpm").joinpath("data/reel_moisture_profile.csv").read_text()
    values = np.array([float(line) for line in text.splitlines() if line.strip() and not line.startswith("#")])
    return MeasuredProfile(values[9:459].copy(), 15.0, "% moisture", "QCS 4.0 CD performance-prediction data set")
