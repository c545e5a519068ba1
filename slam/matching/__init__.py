"""Scan matchers behind one interface: ``match(reference, new, T_init, P_init, method=...)``."""

from slam.matching.base import Matcher, MatchResult
from slam.matching.registry import make_matcher, match

__all__ = ["MatchResult", "Matcher", "make_matcher", "match"]
