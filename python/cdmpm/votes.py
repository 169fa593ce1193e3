"""The vote over recent windows (paper eq. 31) with the noise-onset hold-off, and its state as a value.

:class:`VoteRule` holds the settings; :class:`VoteState` is everything the rule remembers between windows (the
last ``n_recent`` decisions per part, the features of the last ``n_average`` windows, the hold-off counter). A state
is never changed in place: :meth:`VoteRule.push` returns the next one, so a monitor's stream can be saved, copied
and resumed exactly.

Noise-onset hold-off: a window that straddles a change of the noise model holds two noise models, which one
``A(q)`` cannot fit; in closed loop the coloured residual then biases the process estimates for as long as the
window overlaps the change. So when the noise part turns negative after a window inside, the votes of the process
parts in that window and the next ``noise_holdoff - 1`` are counted as not negative (the report's ``noise_hold``);
if the noise part returns inside during the hold, the held votes count again. A part whose alarm is already
raised when the hold begins is not held (``VoteRule(holdoff_raised=False)``): its mismatch predates the noise
onset, which cannot have caused it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._params import ParamsMixin
from ._validate import check_int
from .errors import DataError, ParameterError
from .report import NOISE_PART

__all__ = ["VoteRule", "VoteState"]


@dataclass(frozen=True)
class VoteState:
    """What the vote remembers after a window (treat as immutable; :meth:`VoteRule.push` makes the next one).

    Attributes
    ----------
    votes : dict of str to tuple of (bool, bool)
        Per part, ``(negative, held)`` of the last ``n_recent`` windows, oldest first.
    history : dict of str to tuple of ndarray
        Per part, the feature vectors of the last ``n_average`` identifiable windows, oldest first.
    hold : int
        Windows of the hold-off still to come.
    noise_was_negative : bool
        The noise part's decision in the last window.
    exempt : tuple of str
        Parts whose alarm was raised when the current hold began: their votes are not held.
    """

    votes: dict = field(default_factory=dict)
    history: dict = field(default_factory=dict)
    hold: int = 0
    noise_was_negative: bool = False
    exempt: tuple = ()

    def to_dict(self) -> dict:
        """JSON-ready (floats are written by ``repr``, so a round trip is exact)."""
        return {
            "votes": {k: [[bool(n), bool(h)] for n, h in v] for k, v in self.votes.items()},
            "history": {k: [np.asarray(x, float).tolist() for x in v] for k, v in self.history.items()},
            "hold": int(self.hold),
            "noise_was_negative": bool(self.noise_was_negative),
            "exempt": list(self.exempt),
        }

    @classmethod
    def from_dict(cls, d: dict) -> VoteState:
        try:
            return cls(
                votes={str(k): tuple((bool(n), bool(h)) for n, h in v) for k, v in d["votes"].items()},
                history={str(k): tuple(np.asarray(x, dtype=float) for x in v) for k, v in d["history"].items()},
                hold=check_int(d["hold"], "votes.hold", minimum=0),
                noise_was_negative=bool(d["noise_was_negative"]),
                exempt=tuple(str(p) for p in d.get("exempt", ())),  # (states saved before format 4: none)
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DataError(f"not a saved vote state: {type(exc).__name__}: {exc}") from None


def _check_vote(n_recent, threshold, where: str) -> None:
    at = f"{where}: " if where else ""
    check_int(n_recent, f"{at}n_recent", minimum=1)
    if (isinstance(threshold, bool) or not isinstance(threshold, (int, float, np.floating))
            or not 0 < threshold <= 1):
        raise ParameterError(f"{at}threshold must be in (0, 1], got {threshold!r}")


class VoteRule(ParamsMixin):
    """Score ``s`` = fraction of the last ``n_recent`` windows with ``p < 0``; alarm when ``s >= threshold``.

    Parameters
    ----------
    n_recent : int
        Windows in the score (paper ``n_T``, default 5). Windows before the first and windows that are not
        identifiable count as not negative; the divisor is always ``n_recent``.
    threshold : float
        Alarm when ``s >= threshold``, in (0, 1] (default 0.6: 3 of the last 5 windows outside).
    noise_holdoff : int, optional
        Windows whose process votes are held after a noise-model change starts (module docstring); default
        ``ceil(window / step) + 2 + n_average - 1 - (votes_needed - 1)``: the windows that straddle a change and
        its ramp and the means that still hold one of them, less the ``votes_needed - 1`` of them that the vote
        absorbs (an alarm needs ``votes_needed`` negative windows, so the straddle's last ``votes_needed - 1``
        cannot raise one alone). 0 disables. Until format 4 the default held those ``votes_needed - 1`` windows
        too (6 windows instead of 4 at the defaults; docs/monitoring.md measures both), and monitors saved so
        load with that number.
    holdoff_raised : bool
        Whether the hold-off also holds a part whose alarm is already raised when it begins (default False: such
        a part keeps voting, since its mismatch predates the noise onset). Monitors saved before format 4 held
        it, and load with True.
    holdoff_started : bool
        Whether the hold-off also holds a part that already had ``votes_needed - 1`` negative votes among its last
        ``n_recent`` when it begins (default False: such a part keeps voting, so a process change that itself
        moves the noise part a little does not hold its own alarm back; docs/monitoring.md). Monitors saved
        before format 5 held it, and load with True.
    n_average : int
        Windows whose mean features are scored (default 1: each window alone). Windows before ``n_average``
        identifiable ones are in do not vote.
    parts : dict of str to dict, optional
        A part's own vote, ``{"alignment": {"n_recent": 10, "threshold": 0.5}}``: its ``n_recent`` and
        ``threshold`` in place of the two above (either may be left out); each part's threshold is calibrated for
        its own vote. A longer vote lets each window exceed more often for the same alarm rate, which finds a
        weak persistent mismatch in more windows one vote length later, but only as long as the part's normal
        windows are correlated through their shared scans alone. Measured on the alignment part (5 of 10,
        docs/alignment.md): a 1-bin shift in 0.88 of the settled windows instead of 0.75, and ten times the
        false alarms, because the closed loop's mapping estimate wanders slowly. :meth:`of` gives the rule a
        part votes by.
    """

    _PARAMS = ("n_recent", "threshold", "noise_holdoff", "n_average", "parts", "holdoff_raised", "holdoff_started")
    _OWN = ("n_recent", "threshold")

    def __init__(self, n_recent=5, threshold=0.6, noise_holdoff=None, n_average=1, parts=None,
                 holdoff_raised=False, holdoff_started=False):
        self.n_recent = n_recent
        self.threshold = threshold
        self.noise_holdoff = noise_holdoff
        self.n_average = n_average
        self.parts = parts
        self.holdoff_raised = holdoff_raised
        self.holdoff_started = holdoff_started

    def check(self) -> None:
        """Raise :class:`~cdmpm.errors.ParameterError` naming the first bad parameter."""
        _check_vote(self.n_recent, self.threshold, "")
        if self.noise_holdoff is not None:
            check_int(self.noise_holdoff, "noise_holdoff", minimum=0)
        check_int(self.n_average, "n_average", minimum=1)
        for name in ("holdoff_raised", "holdoff_started"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ParameterError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.parts is None:
            return
        if not isinstance(self.parts, dict):
            raise ParameterError(f"parts must be a dict of part name to {{'n_recent': .., 'threshold': ..}}, got "
                                 f"{self.parts!r}")
        for part, own in self.parts.items():
            if not isinstance(part, str) or not isinstance(own, dict) or set(own) - set(self._OWN):
                raise ParameterError(f"parts[{part!r}] must be a dict with keys among {self._OWN}, got {own!r}")
            _check_vote(own.get("n_recent", self.n_recent), own.get("threshold", self.threshold),
                        f"parts[{part!r}]")

    def of(self, part: str) -> VoteRule:
        """The rule ``part`` votes by: its own ``n_recent`` and ``threshold`` where ``parts`` gives them."""
        own = (self.parts or {}).get(part, {})
        return VoteRule(n_recent=own.get("n_recent", self.n_recent), threshold=own.get("threshold", self.threshold),
                        noise_holdoff=self.noise_holdoff, n_average=self.n_average)

    @property
    def votes_needed(self) -> int:
        """Negative windows among the last ``n_recent`` that raise an alarm (of a part: ``of(part).votes_needed``)."""
        return int(np.ceil(float(self.threshold) * int(self.n_recent) - 1e-9))

    def holdoff(self, window: int, step: int) -> int:
        if self.noise_holdoff is not None:
            return int(self.noise_holdoff)
        straddle = -(-int(window) // int(step)) + 2 + int(self.n_average) - 1
        return max(straddle - (self.votes_needed - 1), 0)

    def start(self, parts) -> VoteState:
        """The state before the first window."""
        return VoteState(votes={p: () for p in parts}, history={p: () for p in parts})

    def remember(self, state: VoteState, features: dict) -> tuple:
        """Add an identifiable window's features; returns ``(state, means)``, ``means[part]`` None until
        ``n_average`` windows are in."""
        k = int(self.n_average)
        history, means = {}, {}
        for part, x in features.items():
            h = (*state.history.get(part, ()), np.asarray(x, dtype=float))[-k:]
            history[part] = h
            means[part] = (h[0] if k == 1 else np.mean(h, axis=0)) if len(h) == k else None
        return VoteState(votes=state.votes, history=history, hold=state.hold,
                         noise_was_negative=state.noise_was_negative, exempt=state.exempt), means

    def push(self, state: VoteState, p: dict, *, window: int, step: int, holds=None) -> tuple:
        """One window's decision values (``p[part]``, NaN = does not vote): returns ``(state, s, held)``.

        ``holds``: the parts whose votes the noise-onset hold-off holds (default every part but the noise part).
        """
        holds = tuple(q for q in p if q != NOISE_PART) if holds is None else tuple(holds)
        noise_neg = bool(p.get(NOISE_PART, np.nan) < 0)
        votes: dict = dict(state.votes)
        hold, exempt = state.hold, state.exempt
        if hold and not noise_neg:
            # The noise part is back inside: the onset was a blip, not a change. Count the held votes again.
            hold, exempt = 0, ()
            votes = {part: tuple((n, False) for n, _ in v) for part, v in votes.items()}
        elif noise_neg and not state.noise_was_negative:
            hold = self.holdoff(window, step)
            exempt = tuple(q for q in holds if self._exempt(q, votes.get(q, ())))
        held = hold > 0
        hold = max(hold - 1, 0)
        s = {}
        for part, value in p.items():
            n = int(self.of(part).n_recent)
            negative = bool(value < 0)  # NaN (not identifiable) is not negative
            v = (*votes.get(part, ()), (negative, held and part in holds and part not in exempt))[-n:]
            votes[part] = v
            s[part] = _score(v, n)
        new = VoteState(votes={k: tuple(v) for k, v in votes.items()}, history=state.history, hold=hold,
                        noise_was_negative=noise_neg, exempt=exempt if hold else ())
        return new, s, held

    def _exempt(self, part: str, votes) -> bool:
        """Whether a hold-off that begins now leaves ``part`` voting, by its last votes ``((negative, held), ...)``:
        its alarm is raised (unless ``holdoff_raised``), or it is one vote short (unless ``holdoff_started``)."""
        own = self.of(part)
        negatives = sum(neg and not h for neg, h in votes[-int(own.n_recent):])
        if not self.holdoff_started and own.votes_needed > 1 and negatives >= own.votes_needed - 1:
            return True
        return not self.holdoff_raised and _score(votes, int(own.n_recent)) >= float(own.threshold)


def _score(votes, n_recent: int) -> float:
    """``s``: the share of the last ``n_recent`` windows that are negative and not held."""
    return sum(neg and not h for neg, h in votes) / n_recent
