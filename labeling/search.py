"""Searching t_stop, the latest frame at which an e-stop still prevents the failure (paper Sec. IV-A).

Every strategy works on all failed rollouts at once: each round collects one or more candidate stop
frames per unfinished rollout and asks an *oracle* for all of them in one batched call (one vmapped MJX
replay or one multi-threaded C MuJoCo call). The oracle maps ``(rollout_index, frame)`` pairs, two (P,)
int arrays, to (P,) bools: True where an e-stop pressed at that frame still ends in a fall.

The search interval is ``(lo, hi)`` with ``lo = -1`` (a virtual "stop before the start", safe) and
``hi = t_fail`` (an e-stop at t_fail cannot help: the object is already down), so a rollout without any
safe frame gets ``t_stop = -1``.

- ``bisection``: one candidate per rollout per round, the midpoint; ceil(log2(t_fail + 1)) rounds. With
  ``depth`` d > 1 a round runs the next d levels of the bisection tree at once (2^d - 1 candidates: the
  midpoint, the midpoints of both halves, ...) and then walks them as d sequential rounds would:
  **the same t_stop as plain bisection for any outcomes**, monotone or not, in ceil(rounds / d) rounds
  for (2^d - 1) / d times the replays (speculative bisection: fewer sequential rounds where a round's
  latency, not its replays, is the cost, as on the device labeller).
- ``kary``: K evenly spaced candidates per rollout per round; ceil(log_{K+1}(t_fail + 1)) rounds. The
  interval shrinks to the gap between the last safe candidate before the first failing one and it.
- ``sweep``: every frame 0 .. t_fail - 1 in one round. It defines t_stop for rollouts whose outcome is
  not monotone in the stop frame: **t_stop is the latest safe frame before the first frame from which
  every later stop fails**, and reports whether the outcome was monotone.

For a monotone outcome all three return the same frame. Bisection and K-ary always end on a boundary
(an e-stop at t_stop is safe, at t_stop + 1 it fails), which is the paper's definition, but on a
non-monotone outcome that boundary can be an earlier one than the sweep's.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax.numpy as jnp
import numpy as np

STRATEGIES = ("bisection", "kary", "sweep")

Oracle = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclasses.dataclass
class SearchResult:
    t_stop: np.ndarray
    """(B,) int32 latest safe stop frame; -1 where no frame is safe."""
    monotone: np.ndarray
    """(B,) bool: the outcome was checked monotone (sweep only; True where not checked)."""
    rounds: int
    """Sequential oracle calls."""
    replays: int
    """Replays run (candidate frames evaluated) in total."""


def search_stop_frames(oracle: Oracle, t_fail: np.ndarray, strategy: str = "bisection", k: int = 7,
                       progress: Callable[[int], None] | None = None, depth: int = 1) -> SearchResult:
    """t_stop for rollouts failing at ``t_fail`` (B,) (every entry >= 0) with the given strategy
    (``k``: K-ary candidates a round; ``depth``: bisection levels a round).

    ``progress`` is called with the number of replays after each round."""
    t_fail = np.asarray(t_fail, np.int64)
    if t_fail.ndim != 1 or np.any(t_fail < 0):
        raise ValueError(f"t_fail: expected (B,) non-negative frames, got shape {t_fail.shape} "
                         f"with minimum {t_fail.min() if t_fail.size else None}")
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: unknown {strategy!r}; choose from {STRATEGIES}")
    if strategy == "kary" and k < 1:
        raise ValueError(f"k: K-ary search needs k >= 1 candidates per round, got {k}")
    if not (isinstance(depth, int) and 1 <= depth <= MAX_DEPTH):
        raise ValueError(f"depth: bisection levels a round must be an int in 1..{MAX_DEPTH}, got {depth!r}")
    if strategy == "sweep":
        return _sweep(oracle, t_fail, progress)
    return _narrow(oracle, t_fail, Round(strategy, k, depth), progress)


MAX_DEPTH = 6
"""At most 63 candidates a round for the bisection tree."""


@dataclasses.dataclass(frozen=True)
class Round:
    """One round's rule of the interval strategies: ``kary`` (``k`` evenly spaced candidates) or
    ``bisection`` (``depth`` levels of the bisection tree). NumPy in, NumPy out; JAX in, JAX out."""

    strategy: str
    k: int = 7
    depth: int = 1

    @property
    def slots(self) -> int:
        """Candidates a rollout can get in one round."""
        return 2 ** self.depth - 1 if self.strategy == "bisection" else self.k

    def candidates(self, lo, hi):
        """(cand, ok), each (B, slots): the round's candidate frames inside (lo, hi) and which run."""
        return tree_candidates(lo, hi, self.depth) if self.strategy == "bisection" else candidates(lo, hi, self.k)

    def narrow(self, lo, hi, cand, outcome):
        """(lo, hi) after the round's ``outcome`` (B, slots): 0 not run, 1 safe, 2 fails."""
        if self.strategy == "bisection":
            return tree_narrow(lo, hi, cand, outcome)
        return narrow(lo, hi, cand, outcome)


def tree_candidates(lo, hi, depth: int):
    """The nodes of the bisection tree of ``depth`` levels inside (lo, hi) (B,), in heap order (node i's
    fails child 2i + 1 holds the lower half (lo, m), its safe child 2i + 2 the upper half (m, hi)), and
    which are run (B, 2^depth - 1): a node runs where its interval has an inner frame, its midpoint
    lo + (hi - lo) // 2 (plain bisection's candidate). Distinct nodes of one row are distinct frames."""
    xp = np if isinstance(lo, np.ndarray) else jnp
    bounds, cand, ok = [(lo, hi)], [], []
    for i in range(2 ** depth - 1):
        l, h = bounds[i]
        m = l + (h - l) // 2
        run = h - l > 1
        cand.append(m)
        ok.append(run)
        bounds += [(l, xp.where(run, m, h)), (xp.where(run, m, l), h)]  # an empty node's children: empty
    return xp.stack(cand, axis=1), xp.stack(ok, axis=1)


def tree_narrow(lo, hi, cand, outcome):
    """(lo, hi) after a round of ``tree_candidates``: the path that sequential bisection would take,
    node by node, until a node that did not run (its interval has no inner frame)."""
    xp = np if isinstance(lo, np.ndarray) else jnp
    rows = xp.arange(lo.shape[0])
    node = xp.zeros(lo.shape[0], lo.dtype)
    n = cand.shape[1]
    for _ in range(int(math.log2(n + 1))):
        at = xp.minimum(node, n - 1)
        o = xp.where(node < n, outcome[rows, at], 0)
        c = cand[rows, at]
        hi = xp.where(o == 2, c, hi)
        lo = xp.where(o == 1, c, lo)
        node = xp.where(o == 2, 2 * node + 1, xp.where(o == 1, 2 * node + 2, n))
    return lo, hi


def candidates(lo, hi, k: int):
    """The K candidate frames of one round inside each interval (lo, hi) (B,) and which are run (B, K).

    Evenly spaced; when the gap has at most K inner frames, all of them; duplicates (small gaps) are
    not run twice. NumPy in, NumPy out; JAX in, JAX out (the device labeller runs the same rule)."""
    xp = np if isinstance(lo, np.ndarray) else jnp
    j = xp.arange(1, k + 1)
    gap = (hi - lo)[:, None]
    cand = xp.where(gap - 1 <= k, lo[:, None] + j[None], lo[:, None] + (j[None] * gap) // (k + 1))
    ok = (cand > lo[:, None]) & (cand < hi[:, None])
    ok &= xp.concatenate([xp.ones((lo.shape[0], 1), bool), cand[:, 1:] > cand[:, :-1]], axis=1)
    return cand, ok


def narrow(lo, hi, cand, outcome):
    """The intervals after a round: ``outcome`` (B, K) is 0 not run, 1 safe, 2 fails. The new hi is
    the first failing candidate, the new lo the last safe candidate before it (NumPy or JAX)."""
    xp = np if isinstance(lo, np.ndarray) else jnp
    k = cand.shape[1]
    rows = xp.arange(cand.shape[0])
    failing = outcome == 2
    first_fail = xp.where(failing.any(1), xp.argmax(failing, 1), k)
    new_hi = xp.where(first_fail < k, cand[rows, xp.minimum(first_fail, k - 1)], hi)
    safe_before = (outcome == 1) & (xp.arange(k)[None] < first_fail[:, None])
    last_safe = xp.where(safe_before.any(1), k - 1 - xp.argmax(safe_before[:, ::-1], 1), -1)
    new_lo = xp.where(last_safe >= 0, cand[rows, xp.maximum(last_safe, 0)], lo)
    return new_lo, new_hi


def _narrow(oracle: Oracle, t_fail: np.ndarray, rule: Round, progress) -> SearchResult:
    b = t_fail.size
    lo = np.full(b, -1, np.int64)
    hi = t_fail.copy()
    rounds = replays = 0
    while True:
        active = np.flatnonzero(hi - lo > 1)
        if active.size == 0:
            break
        cand, ok = rule.candidates(lo[active], hi[active])
        rows, cols = np.nonzero(ok)
        fails = np.asarray(oracle(active[rows], cand[rows, cols]), bool)
        rounds += 1
        replays += rows.size
        outcome = np.zeros(cand.shape, np.int8)  # 0: not run, 1: safe, 2: fails
        outcome[rows, cols] = np.where(fails, 2, 1)
        lo[active], hi[active] = rule.narrow(lo[active], hi[active], cand, outcome)
        if progress is not None:
            progress(rows.size)
    return SearchResult(lo.astype(np.int32), np.ones(b, bool), rounds, replays)


def _sweep(oracle: Oracle, t_fail: np.ndarray, progress) -> SearchResult:
    b = t_fail.size
    rows = np.repeat(np.arange(b), t_fail)
    frames = np.concatenate([np.arange(n) for n in t_fail]) if b else np.zeros(0, np.int64)
    fails = np.asarray(oracle(rows, frames), bool) if rows.size else np.zeros(0, bool)
    if progress is not None:
        progress(rows.size)
    t_stop = np.empty(b, np.int32)
    monotone = np.empty(b, bool)
    offsets = np.concatenate([[0], np.cumsum(t_fail)])
    for i in range(b):
        outcome = np.append(fails[offsets[i]:offsets[i + 1]], True)  # the stop at t_fail fails
        safe = np.flatnonzero(~outcome)
        # First frame from which every later stop fails = one after the last safe frame.
        t_stop[i] = safe[-1] if safe.size else -1
        monotone[i] = safe.size == t_stop[i] + 1  # every frame up to t_stop safe, none after
    return SearchResult(t_stop, monotone, 1 if rows.size else 0, int(rows.size))


def expected_rounds(t_fail: int, strategy: str, k: int = 7, depth: int = 1) -> int:
    """Rounds a strategy needs for one rollout failing at ``t_fail`` (search space t_fail + 1 gaps)."""
    if strategy == "sweep":
        return 1 if t_fail > 0 else 0
    base = 2 ** depth if strategy == "bisection" else k + 1
    return math.ceil(math.log(t_fail + 1, base) - 1e-12) if t_fail > 0 else 0
