"""The paper's trajectory-level metrics (paper section IV-C).

With the alarm time t_pred = the first frame whose predicted risk >= threshold (default 0.5):

    TP    fails, t_pred <= t_stop          FP-2  fails, alarm after t_stop (too late)
    FN    fails, no alarm                  FP-1  succeeds, an alarm
    TN    succeeds, no alarm

precision = TP / (TP + FP-1 + FP-2), recall = TP / (TP + FN), accuracy = (TP + TN) / N and
eta = mean over TP of t_pred / t_stop (frames from t0; an alarm at t_stop = 0 counts as 1). A ratio
with a zero denominator is NaN (written as null in JSON), never a made-up number.

Unpreventable failures (the labeller's t_stop = -1: no e-stop at any frame keeps the object) can never
be a TP, since no alarm can be in time: with an alarm they count as FP-2, without one as FN. Reports
give the figures with them and, for comparison with the paper (whose t_stop always exists), without
them (the "preventable only" row of ``evaluation.evaluate_split``; ``preventable`` selects them).
"""

from __future__ import annotations

import numpy as np

CASES = ("TP", "TN", "FN", "FP-1", "FP-2")
TP, TN, FN, FP1, FP2 = range(5)


def alarm_frames(risk: np.ndarray, lengths: np.ndarray | None = None, threshold: float = 0.5,
                 consecutive: int = 1) -> np.ndarray:
    """(B,) first frame with risk >= threshold within each trajectory's length, -1 if none.
    ``risk`` is (B, T); frames at or past ``lengths`` (padding) are ignored. ``consecutive`` > 1: the
    alarm is the last frame of the first run of that many frames over the threshold (a debounced rule,
    beyond the paper's, which is ``consecutive=1``)."""
    risk = np.asarray(risk, np.float64)
    if risk.ndim != 2:
        raise ValueError(f"risk: expected (B, T), got shape {risk.shape}")
    if np.any(np.isnan(risk)):
        raise ValueError("risk: NaN predictions")
    t = risk.shape[1]
    lengths = np.full(risk.shape[0], t) if lengths is None else np.asarray(lengths)
    alarm = (risk >= threshold) & (np.arange(t)[None] < lengths[:, None])
    if consecutive > 1:
        run = np.zeros_like(alarm, dtype=np.int64)
        for i in range(t):  # length of the run of alarmed frames ending at i
            run[:, i] = np.where(alarm[:, i], (run[:, i - 1] if i else 0) + 1, 0)
        alarm = run >= consecutive
    return np.where(alarm.any(1), alarm.argmax(1), -1)


def classify(t_pred: np.ndarray, failed: np.ndarray, t_stop: np.ndarray) -> np.ndarray:
    """(B,) case index into ``CASES`` of every trajectory."""
    t_pred, failed, t_stop = np.asarray(t_pred), np.asarray(failed, bool), np.asarray(t_stop)
    alarm = t_pred >= 0
    # t_stop < 0 (unpreventable): t_pred <= t_stop never holds, so an alarm is FP-2 and none is FN.
    return np.select([failed & alarm & (t_pred <= t_stop), failed & alarm, failed, alarm],
                     [TP, FP2, FN, FP1], TN)


def preventable(failed: np.ndarray, t_stop: np.ndarray) -> np.ndarray:
    """(B,) bool: successes and failures that some e-stop prevents (t_stop >= 0)."""
    return ~np.asarray(failed, bool) | (np.asarray(t_stop) >= 0)


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den else float("nan")


def summarize(cases: np.ndarray, t_pred: np.ndarray, t_stop: np.ndarray) -> dict:
    """Counts of the five cases plus precision, accuracy, recall and eta."""
    cases = np.asarray(cases)
    counts = {name: int(np.sum(cases == k)) for k, name in enumerate(CASES)}
    tp = cases == TP
    ts, tpred = np.asarray(t_stop)[tp].astype(float), np.asarray(t_pred)[tp].astype(float)
    timeliness = np.where(ts > 0, tpred / np.maximum(ts, 1), 1.0)
    return {"n": int(cases.size), **counts,
            "precision": _ratio(counts["TP"], counts["TP"] + counts["FP-1"] + counts["FP-2"]),
            "accuracy": _ratio(counts["TP"] + counts["TN"], cases.size),
            "recall": _ratio(counts["TP"], counts["TP"] + counts["FN"]),
            "eta": float(np.mean(timeliness)) if timeliness.size else float("nan")}


def evaluate_risks(risk: np.ndarray, lengths: np.ndarray, failed: np.ndarray, t_stop: np.ndarray,
                   threshold: float = 0.5, consecutive: int = 1) -> tuple[dict, np.ndarray, np.ndarray]:
    """Metrics of predicted risk curves (B, T): (summary, t_pred (B,), cases (B,))."""
    t_pred = alarm_frames(risk, lengths, threshold, consecutive)
    cases = classify(t_pred, failed, t_stop)
    return summarize(cases, t_pred, t_stop), t_pred, cases


def threshold_sweep(risk, lengths, failed, t_stop, thresholds=None) -> list[dict]:
    """Precision, accuracy, recall and eta against the alarm threshold."""
    thresholds = np.round(np.linspace(0.05, 0.95, 19), 3) if thresholds is None else thresholds
    return [{"threshold": float(th), **evaluate_risks(risk, lengths, failed, t_stop, float(th))[0]}
            for th in thresholds]


def conformal_threshold(scores: np.ndarray, alpha: float) -> dict:
    """Split-conformal alarm threshold for a target false-alarm rate on successful trajectories.

    ``scores`` (n,) are the maximum risks of n calibration successes (not used in training). With
    k = ceil((n + 1)(1 - alpha)), the alarm rule "risk >= threshold" with the threshold just above the
    k-th smallest score raises an alarm on a new, exchangeable success with probability at most
    1 - k / (n + 1) <= alpha, and (without ties) more than 1 - (k + 1) / (n + 1) >= alpha - 1 / (n + 1).
    If k > n no threshold within the scores keeps the guarantee: the threshold is +inf (never alarm).

    Returns ``threshold``, ``alpha``, ``n``, ``k`` and ``bound`` (the guaranteed false-alarm rate,
    1 - k / (n + 1)).
    """
    scores = np.sort(np.asarray(scores, np.float64).ravel())
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha: expected (0, 1), got {alpha}")
    if scores.size == 0 or not np.all(np.isfinite(scores)):
        raise ValueError("scores: expected finite calibration scores, got none or non-finite ones")
    n = scores.size
    k = int(np.ceil((n + 1) * (1.0 - alpha)))
    if k > n:
        return {"threshold": float("inf"), "alpha": alpha, "n": n, "k": k, "bound": 0.0}
    return {"threshold": float(np.nextafter(scores[k - 1], np.inf)), "alpha": alpha, "n": n, "k": k,
            "bound": 1.0 - k / (n + 1)}
