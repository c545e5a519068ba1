"""The one factory that reads MatcherConfig, and a one-call ``match`` convenience."""

from __future__ import annotations

from typing import Any

from numpy.typing import ArrayLike
from pydantic import ValidationError

from slam.config import MatcherConfig, MatcherMethod
from slam.errors import ConfigError
from slam.matching.base import Matcher, MatchResult
from slam.matching.icp import PointToLineICP, PointToPointICP
from slam.matching.pic import PICMatcher
from slam.scan import Points2D


def make_matcher(config: MatcherConfig | None = None) -> Matcher:
    """The matcher config.method names, built from the config's plain numbers."""
    c = config or MatcherConfig()
    common = dict(
        max_iterations=c.max_iterations,
        epsilon_xy_m=c.epsilon_xy_m,
        epsilon_theta_rad=c.epsilon_theta_rad,
        max_correspondence_m=c.max_correspondence_m,
        min_inliers=c.min_inliers,
    )
    if c.method is MatcherMethod.pic:
        return PICMatcher(confidence=c.confidence, candidates=c.candidates, **common)
    if c.method is MatcherMethod.icp:
        return PointToPointICP(trim_factor=c.trim_factor, **common)
    if c.method is MatcherMethod.icp_point_to_line:
        return PointToLineICP(trim_factor=c.trim_factor, **common)
    raise ConfigError(f"matcher.method: unknown method {c.method!r}")  # pragma: no cover


def match(
    reference: Points2D,
    new: Points2D,
    T_init: ArrayLike,
    P_init: ArrayLike,
    method: str | MatcherMethod = "pic",
    **params: Any,
) -> MatchResult:
    """Match once with ``method``; params are MatcherConfig fields (e.g. max_iterations=20).

    Bad values raise ConfigError naming the field. Building the matcher is cheap; the
    reference's k-d tree and derived arrays are cached on the Points2D, not the matcher.
    """
    try:
        config = MatcherConfig(method=MatcherMethod(method), **params)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"matcher.{loc}: {first['msg']}") from exc
    except ValueError as exc:
        raise ConfigError(f"matcher.method: {exc}") from exc
    return make_matcher(config).match(reference, new, T_init, P_init)
