"""The receiver's recent motion from a track of estimates: what the acoustic chain's feedback
(sources.AcousticSource) and the clock check along the acoustic track (em_referee.EmReferee)
both take from the estimates they keep."""

from __future__ import annotations

import numpy as np


def recent_motion(history, span_s: float = 1.0):
    """The velocity over the last ``span_s`` of (t, position) pairs (least squares) and the
    positions' RMS scatter about that line, or None with fewer than four."""
    recent = [h for h in history[-40:] if h[0] >= history[-1][0] - span_s] if history else []
    if len(recent) < 4:
        return None
    ts = np.array([h[0] for h in recent])
    ps = np.array([h[1] for h in recent])
    A = np.column_stack([np.ones_like(ts), ts - ts[-1]])
    coef = np.linalg.lstsq(A, ps, rcond=None)[0]
    scatter = float(np.sqrt(np.mean(np.sum((ps - A @ coef) ** 2, axis=1))))
    return coef[1], scatter


def recent_velocity(history, span_s: float = 1.0):
    """The velocity over the last ``span_s`` of (t, position) pairs, or None with fewer than four."""
    motion = recent_motion(history, span_s)
    return None if motion is None else motion[0]
