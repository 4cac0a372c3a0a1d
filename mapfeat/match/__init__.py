"""HMM map matching of GPS traces onto a ``RoadGraph`` (Newson & Krumm 2009).

Public API: :func:`match_trace` (one trace), :class:`Matcher` (a matcher bound to one
graph, for many traces), :class:`MatchConfig`, :class:`MatchResult` and
:func:`match_store` (every drive of a feature store); :class:`OnlineMatcher` and
:func:`match_stream` (fixed-lag, fix by fix). See ``docs/match.md``.
"""

from __future__ import annotations

from mapfeat.match.config import MatchConfig, MatchResult
from mapfeat.match.online import OnlineMatcher, match_stream
from mapfeat.match.store_job import match_store
from mapfeat.match.trace import Matcher, match_trace

__all__ = [
    "match_trace",
    "Matcher",
    "MatchConfig",
    "MatchResult",
    "match_store",
    "OnlineMatcher",
    "match_stream",
]
