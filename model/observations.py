"""What the state tokenizer reads of a robot's observations, torch-free.

A scan-pair tokenizer (``PactConfig.pairs_scans``) reads each scan with the one before it, so
whoever feeds it must keep the previous scan: training windows and evaluation pair a recorded
episode's scans, the exporter's checks a test drive's, and the server each robot's as they
arrive. They all pair here, so a served model sees exactly what it was trained on.
"""

from __future__ import annotations

import numpy as np


def tokenizer_inputs(observations: np.ndarray, scan_pairs: bool) -> np.ndarray:
    """One trajectory's observations [T, ...] as its state tokenizer reads them: unchanged, or
    with ``scan_pairs`` its scans [T, beams] as pairs [T, 2, beams] of (s_{t-1}, s_t), the first
    scan paired with itself (no motion seen yet, as a robot's first)."""
    if not scan_pairs:
        return observations
    return np.stack([np.concatenate([observations[:1], observations[:-1]]), observations], axis=1)


def pair_with_previous(previous: np.ndarray | None, scan: np.ndarray) -> np.ndarray:
    """A robot's newest scan [beams] as the pair [2, beams] (s_{t-1}, s_t); ``previous`` None
    (the first scan of a window) pairs it with itself, as :func:`tokenizer_inputs` does."""
    return np.stack([scan if previous is None else previous, scan])
