"""The published-label rule: a stream's window scores in, the label to publish out.

A window's evidence enters as a vector of log-scores over the decoder's
S = C + 1 states, the C classes and :data:`~motiond.models.matching.UNKNOWN`
last (:func:`window_log_scores`):

1. :func:`distance_log_scores` is the one place today's nearest-prototype
   distances become per-class log-scores: ``log_softmax(-d / temperature)``,
   a (C,) log-probability per window (temperature 1: one unit of normalised
   descriptor distance is one unit of log-score). A decision that yields
   per-class log-probabilities itself replaces this function and nothing
   else.
2. :func:`with_unknown` adds the unknown state. Rejection stays the
   matcher's decision (its per-class thresholds): a rejected window says
   "unknown" with probability ``1 - REJECTION_EPSILON`` and spreads
   ``REJECTION_EPSILON`` over the classes by their log-scores; an accepted
   window gives unknown ``REJECTION_EPSILON`` and the classes the rest. So
   every rule can publish ``unknown``, a stream of rejected windows ends in
   it, and one rejected window among accepted ones is outvoted like any
   other outlier. The argmax of a window's vector is today's window label
   (nearest class, or unknown when rejected) for C < 99 classes.

The rules, each a frozen parameter object whose :meth:`start` gives one
stream's state with ``update(scores) -> state index``:

- :class:`MajorityRule` (``"majority"``): the label most frequent among the
  argmax of the last k windows; the published label stays while it ties,
  else the latest of the tied (k = 1: each window's own label).
- :class:`HysteresisRule` (``"hysteresis"``): the published label changes
  only when another state is the window's argmax and leads the published
  one by at least ``margin`` (log-score) for k windows in a row.
- :class:`ForwardRule` (``"forward"``): a causal max-product forward
  (online Viterbi) filter with a constant switching cost:
  ``delta_t(j) = s_t(j) + max(delta_{t-1}(j), max_i delta_{t-1}(i) - cost)``,
  publishing ``argmax_j delta_t(j)`` (the end of the best label path so far;
  the published one kept on a tie). A larger cost is steadier and slower.

Any rule may open a stream cautiously (:class:`OnsetRule`, the ``onset_margin``
key of a rule's description): until a stream's first class is published it
publishes unknown, and the first class is that of the first window whose
argmax is a class leading every other class by at least the onset margin
(log-score: the window is accepted, and its ``margin`` on the wire, the
distance to the second-nearest class minus the nearest, is at least that).
From that window on the rule runs as it would from a stream's first window. A stream's opening
windows often show the standing or turning that begins most motions, which
any class fits about equally well; the margin waits for the motion itself.

:func:`decode` runs a rule over a whole sequence window by window;
:func:`majority_batch`, :func:`hysteresis_batch` and :func:`forward_batch`
are batch forms (many streams of equal length at once) the tests check the
streaming states against.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, Protocol

import numpy as np
from numpy.typing import ArrayLike

from motiond.errors import SpecError
from motiond.types import FloatArray, IntArray

__all__ = [
    "REJECTION_EPSILON",
    "RULES",
    "DecoderState",
    "ForwardRule",
    "HysteresisRule",
    "LabelRule",
    "MajorityRule",
    "OnsetRule",
    "decode",
    "distance_log_scores",
    "forward_batch",
    "hysteresis_batch",
    "majority_batch",
    "onset_index",
    "rule_from_dict",
    "window_log_scores",
    "with_unknown",
]

#: The names of the rules, as settings and manifests give them.
RULES: Final = ("majority", "hysteresis", "forward")
#: Probability a rejected window leaves to the classes (and an accepted one to unknown).
REJECTION_EPSILON: Final = 0.01


def distance_log_scores(distances: ArrayLike, temperature: float = 1.0) -> FloatArray:
    """Per-class log-scores of windows from their nearest-prototype distances.

    ``log_softmax(-d / temperature)`` per window: the one conversion of
    :attr:`~motiond.models.matching.Match.distances` into the decoders'
    evidence.

    Parameters
    ----------
    distances : (n, C) float array
        Distance of each window to the nearest prototype of each class.
    temperature : float
        Distance per unit of log-score (> 0).

    Returns
    -------
    (n, C) float array
        Log-probabilities: each row's exponentials sum to 1.
    """
    if not (math.isfinite(temperature) and temperature > 0):
        raise SpecError(f"temperature must be a positive number, got {temperature!r}")
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] < 1:
        raise SpecError(f"distances must be an (n, C) array with C >= 1, got shape {d.shape}")
    z = -d / temperature
    z -= z.max(axis=1, keepdims=True)
    out: FloatArray = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
    return out


def with_unknown(log_scores: ArrayLike, rejected: ArrayLike) -> FloatArray:
    """Add the unknown state (last column) to per-class log-probabilities.

    Parameters
    ----------
    log_scores : (n, C) float array
        Per-class log-probabilities of each window.
    rejected : (n,) bool array
        Windows the matcher rejected.

    Returns
    -------
    (n, C + 1) float array
        The module docstring's mixture: a rejected window gives unknown
        ``log(1 - eps)`` and each class ``log(eps) + its log-score``; an
        accepted one the other way round.
    """
    s = np.asarray(log_scores, dtype=np.float64)
    r = np.asarray(rejected, dtype=bool)
    if s.ndim != 2 or r.shape != (s.shape[0],):
        raise SpecError(f"log_scores must be (n, C) and rejected (n,), got {s.shape} and {r.shape}")
    eps, keep = math.log(REJECTION_EPSILON), math.log1p(-REJECTION_EPSILON)
    out = np.empty((s.shape[0], s.shape[1] + 1))
    out[:, :-1] = s + np.where(r, eps, keep)[:, None]
    out[:, -1] = np.where(r, keep, eps)
    return out


def window_log_scores(distances: ArrayLike, rejected: ArrayLike) -> FloatArray:
    """(n, C + 1) decoder evidence of n windows (:func:`distance_log_scores`, then unknown)."""
    return with_unknown(distance_log_scores(distances), rejected)


class DecoderState(Protocol):
    """One stream's state under a rule."""

    def update(self, scores: FloatArray) -> int:
        """Take one window's (S,) log-scores; return the state to publish (index)."""


class LabelRule(Protocol):
    """A published-label rule: its parameters, and a fresh state per stream."""

    @property
    def name(self) -> str:
        """One of :data:`RULES`."""

    def start(self, n_states: int) -> DecoderState:
        """A new stream's state over ``n_states`` states (C + 1)."""

    def to_dict(self) -> dict[str, Any]:
        """``{"rule": name, ...parameters}`` (manifests, settings, reports)."""


def _check_count(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or int(value) < 1:
        raise SpecError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_cost(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
        raise SpecError(f"{name} must be a number >= 0, got {value!r}")
    x = float(value)
    if not (math.isfinite(x) and x >= 0):
        raise SpecError(f"{name} must be a finite number >= 0, got {value!r}")
    return x


def _scores(scores: ArrayLike, n: int) -> FloatArray:
    s = np.asarray(scores, dtype=np.float64)
    if s.shape != (n,):
        raise SpecError(f"a window's scores must be ({n},) (C + 1 states), got shape {s.shape}")
    return s


# ----------------------------------------------------------------- majority


@dataclass(frozen=True)
class MajorityRule:
    """The majority of the argmax of a stream's last ``windows`` windows.

    Parameters
    ----------
    windows : int
        k >= 1 (1: each window's own label).
    """

    windows: int = 5

    def __post_init__(self) -> None:
        _check_count("windows", self.windows)

    @property
    def name(self) -> str:
        """``"majority"``."""
        return "majority"

    def start(self, n_states: int) -> MajorityState:
        """A new stream's state."""
        return MajorityState(self.windows, n_states)

    def to_dict(self) -> dict[str, Any]:
        """``{"rule": "majority", "windows": k}``."""
        return {"rule": self.name, "windows": self.windows}


class MajorityState:
    """One stream under :class:`MajorityRule`."""

    def __init__(self, windows: int, n_states: int) -> None:
        self.windows = windows
        self.n_states = n_states
        self.recent: deque[int] = deque()
        self.published: int | None = None

    def update(self, scores: FloatArray) -> int:
        """Take one window's (S,) log-scores; return the state to publish."""
        s = _scores(scores, self.n_states)
        self.published = _majority_step(
            self.recent, int(np.argmax(s)), self.windows, self.published
        )
        return self.published


def _majority_step(recent: deque[int], label: int, k: int, published: int | None) -> int:
    recent.append(label)
    while len(recent) > k:
        recent.popleft()
    # A dict, not a Counter: k is small and this runs once per window of every stream.
    counts: dict[int, int] = {}
    for lab in recent:
        counts[lab] = counts.get(lab, 0) + 1
    best = max(counts.values())
    if published is not None and counts.get(published, 0) == best:
        return published
    return next(lab for lab in reversed(recent) if counts[lab] == best)


def majority_batch(scores: ArrayLike, windows: int) -> IntArray:
    """:class:`MajorityRule` over B sequences at once.

    Parameters
    ----------
    scores : (B, T, S) float array
    windows : int

    Returns
    -------
    (B, T) int array
        The published state after each window.
    """
    s = np.asarray(scores, dtype=np.float64)
    k = _check_count("windows", windows)
    b, t, n = s.shape
    labels = np.argmax(s, axis=2)
    onehot = np.zeros((b, t + 1, n), dtype=np.int64)
    np.put_along_axis(onehot[:, 1:], labels[:, :, None], 1, axis=2)
    cum = np.cumsum(onehot, axis=1)
    out = np.zeros((b, t), dtype=np.intp)
    rows = np.arange(b)
    for i in range(t):
        counts = cum[:, i + 1] - cum[:, max(0, i + 1 - k)]
        best = counts.max(axis=1)
        # The latest of the tied: the tied label whose last occurrence in the window is latest.
        recent = labels[:, max(0, i + 1 - k) : i + 1]
        tied = counts[rows[:, None], recent] == best[:, None]
        latest = recent[rows, recent.shape[1] - 1 - np.argmax(tied[:, ::-1], axis=1)]
        if i == 0:
            out[:, i] = latest
        else:
            prev = out[:, i - 1]
            out[:, i] = np.where(counts[rows, prev] == best, prev, latest)
    return out


# ----------------------------------------------------------------- hysteresis


@dataclass(frozen=True)
class HysteresisRule:
    """Switch only when another state leads the published one for k windows.

    Parameters
    ----------
    margin : float
        How far (log-score) the window's argmax must lead the published state.
    windows : int
        In how many consecutive windows (the same challenger each time).
    """

    margin: float = 1.0
    windows: int = 2

    def __post_init__(self) -> None:
        _check_cost("margin", self.margin)
        _check_count("windows", self.windows)

    @property
    def name(self) -> str:
        """``"hysteresis"``."""
        return "hysteresis"

    def start(self, n_states: int) -> HysteresisState:
        """A new stream's state."""
        return HysteresisState(float(self.margin), self.windows, n_states)

    def to_dict(self) -> dict[str, Any]:
        """``{"rule": "hysteresis", "margin": m, "windows": k}``."""
        return {"rule": self.name, "margin": float(self.margin), "windows": self.windows}


class HysteresisState:
    """One stream under :class:`HysteresisRule`."""

    def __init__(self, margin: float, windows: int, n_states: int) -> None:
        self.margin = margin
        self.windows = windows
        self.n_states = n_states
        self.published: int | None = None
        self.challenger: int | None = None
        self.run = 0

    def update(self, scores: FloatArray) -> int:
        """Take one window's (S,) log-scores; return the state to publish."""
        s = _scores(scores, self.n_states)
        top = int(np.argmax(s))
        if self.published is None:
            self.published = top
            return top
        if top != self.published and s[top] - s[self.published] >= self.margin:
            self.run = self.run + 1 if top == self.challenger else 1
            self.challenger = top
            if self.run >= self.windows:
                self.published, self.challenger, self.run = top, None, 0
        else:
            self.challenger, self.run = None, 0
        return self.published


def hysteresis_batch(scores: ArrayLike, margin: float, windows: int) -> IntArray:
    """:class:`HysteresisRule` over B sequences at once: (B, T, S) -> (B, T) states."""
    s = np.asarray(scores, dtype=np.float64)
    m, k = _check_cost("margin", margin), _check_count("windows", windows)
    b, t, _ = s.shape
    out = np.zeros((b, t), dtype=np.intp)
    if t == 0:
        return out
    rows = np.arange(b)
    top = np.argmax(s, axis=2)
    published = top[:, 0].copy()
    challenger = np.full(b, -1)
    run = np.zeros(b, dtype=np.intp)
    out[:, 0] = published
    for i in range(1, t):
        lead = (top[:, i] != published) & (s[rows, i, top[:, i]] - s[rows, i, published] >= m)
        run = np.where(lead, np.where(top[:, i] == challenger, run + 1, 1), 0)
        challenger = np.where(lead, top[:, i], -1)
        switch = run >= k
        published = np.where(switch, top[:, i], published)
        run = np.where(switch, 0, run)
        challenger = np.where(switch, -1, challenger)
        out[:, i] = published
    return out


# ----------------------------------------------------------------- forward


@dataclass(frozen=True)
class ForwardRule:
    """A causal forward (online Viterbi) filter with a constant switching cost.

    Parameters
    ----------
    switch_cost : float
        Log-score a change of state costs (0: each window's own argmax).
    """

    switch_cost: float = 4.0

    def __post_init__(self) -> None:
        _check_cost("switch_cost", self.switch_cost)

    @property
    def name(self) -> str:
        """``"forward"``."""
        return "forward"

    def start(self, n_states: int) -> ForwardState:
        """A new stream's state."""
        return ForwardState(float(self.switch_cost), n_states)

    def to_dict(self) -> dict[str, Any]:
        """``{"rule": "forward", "switch_cost": c}``."""
        return {"rule": self.name, "switch_cost": float(self.switch_cost)}


class ForwardState:
    """One stream under :class:`ForwardRule`.

    Attributes
    ----------
    delta : (S,) float array or None
        The best path score ending in each state, minus the best (so the
        best is 0 and none is below ``-switch_cost``); None before the first
        window.
    """

    def __init__(self, switch_cost: float, n_states: int) -> None:
        self.switch_cost = switch_cost
        self.n_states = n_states
        self.delta: FloatArray | None = None
        self.published: int | None = None

    def update(self, scores: FloatArray) -> int:
        """Take one window's (S,) log-scores; return the state to publish."""
        s = _scores(scores, self.n_states)
        # The previous best is 0 after normalisation: entering any state costs switch_cost.
        delta = s.copy() if self.delta is None else s + np.maximum(self.delta, -self.switch_cost)
        best = float(delta.max())
        delta -= best
        self.delta = delta
        if self.published is None or delta[self.published] < 0.0:
            self.published = int(np.argmax(delta))
        return self.published


def forward_batch(scores: ArrayLike, switch_cost: float) -> IntArray:
    """:class:`ForwardRule` over B sequences at once: (B, T, S) -> (B, T) states."""
    s = np.asarray(scores, dtype=np.float64)
    cost = _check_cost("switch_cost", switch_cost)
    b, t, _ = s.shape
    out = np.zeros((b, t), dtype=np.intp)
    if t == 0:
        return out
    rows = np.arange(b)
    delta = s[:, 0] - s[:, 0].max(axis=1, keepdims=True)
    published = np.argmax(delta, axis=1)
    out[:, 0] = published
    for i in range(1, t):
        delta = s[:, i] + np.maximum(delta, -cost)
        delta -= delta.max(axis=1, keepdims=True)
        published = np.where(delta[rows, published] < 0.0, np.argmax(delta, axis=1), published)
        out[:, i] = published
    return out


# ----------------------------------------------------------------- onset


@dataclass(frozen=True)
class OnsetRule:
    """Another rule, opened only by a window whose class leads by ``margin``.

    Parameters
    ----------
    inner : LabelRule
        The rule that runs from the opening window on.
    margin : float
        How far (log-score) the opening window's argmax, a class, must lead
        every other class (> 0; a rule without an onset is the rule itself).
    """

    inner: MajorityRule | HysteresisRule | ForwardRule
    margin: float = 0.5

    def __post_init__(self) -> None:
        if _check_cost("onset_margin", self.margin) == 0.0:
            raise SpecError("onset_margin must be > 0 (0: use the rule itself, without an onset)")

    @property
    def name(self) -> str:
        """The inner rule's name."""
        return self.inner.name

    def start(self, n_states: int) -> OnsetState:
        """A new stream's state."""
        return OnsetState(self.inner, float(self.margin), n_states)

    def to_dict(self) -> dict[str, Any]:
        """The inner rule's description with ``"onset_margin": m``."""
        return {**self.inner.to_dict(), "onset_margin": float(self.margin)}


class OnsetState:
    """One stream under :class:`OnsetRule`: unknown until the opening window.

    Attributes
    ----------
    state : DecoderState or None
        The inner rule's state, from the opening window on; None before it.
    """

    def __init__(self, inner: LabelRule, margin: float, n_states: int) -> None:
        self.inner = inner
        self.margin = margin
        self.n_states = n_states
        self.state: DecoderState | None = None

    def update(self, scores: FloatArray) -> int:
        """Take one window's (S,) log-scores; return the state to publish."""
        if self.state is not None:
            return self.state.update(scores)
        s = _scores(scores, self.n_states)
        top = int(np.argmax(s))
        unknown = self.n_states - 1
        if top == unknown:
            return unknown
        others = np.delete(s[:unknown], top)
        if others.size and s[top] - others.max() < self.margin:
            return unknown
        self.state = self.inner.start(self.n_states)
        return self.state.update(s)


def onset_index(scores: ArrayLike, margin: float) -> int:
    """The opening window of :class:`OnsetRule` in a (T, S) sequence (T: none opens it)."""
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] < 2:
        raise SpecError(f"scores must be a (T, S) array with S >= 2, got shape {s.shape}")
    classes = np.sort(s[:, :-1], axis=1)
    lead = classes[:, -1] - classes[:, -2] if classes.shape[1] > 1 else np.inf
    opens = (np.argmax(s, axis=1) != s.shape[1] - 1) & (lead >= margin)
    return int(np.argmax(opens)) if opens.any() else s.shape[0]


# ----------------------------------------------------------------- whole sequences


def decode(rule: LabelRule, scores: ArrayLike) -> IntArray:
    """The rule's published state after each window of one sequence, streamed.

    Parameters
    ----------
    rule : LabelRule
    scores : (T, S) float array

    Returns
    -------
    (T,) int array
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2:
        raise SpecError(f"scores must be a (T, S) array, got shape {s.shape}")
    state = rule.start(s.shape[1])
    return np.array([state.update(row) for row in s], dtype=np.intp)


def rule_from_dict(spec: Mapping[str, Any]) -> LabelRule:
    """The rule that :meth:`LabelRule.to_dict` describes (a manifest's ``label_rule``).

    An ``onset_margin`` above 0 opens the rule with :class:`OnsetRule`;
    missing or 0, the rule opens on a stream's first window.

    Raises
    ------
    SpecError
        An unknown rule, a missing or unknown parameter, or one out of range.
    """
    params = {k: v for k, v in spec.items() if k not in ("rule", "onset_margin")}
    name = spec.get("rule")
    kinds: dict[str, type[MajorityRule] | type[HysteresisRule] | type[ForwardRule]] = {
        "majority": MajorityRule,
        "hysteresis": HysteresisRule,
        "forward": ForwardRule,
    }
    if name not in kinds:
        raise SpecError(f"label rule must be one of {RULES}, got {name!r}")
    try:
        rule = kinds[str(name)](**params)
    except TypeError as exc:
        raise SpecError(f"label rule {name!r}: {exc}") from None
    onset = spec.get("onset_margin", 0.0)
    if _check_cost("onset_margin", onset) == 0.0:
        return rule
    return OnsetRule(rule, float(onset))
