"""One pydantic model per component, combined in SlamConfig.

Algorithms take plain numbers; the factories (``make_matcher``, ``Session``) read these.
Every field has a default that works on all the bundled logs without per-dataset tuning.
"""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from slam.errors import ConfigError


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MatcherMethod(StrEnum):
    pic = "pic"
    icp = "icp"
    icp_point_to_line = "icp_point_to_line"


class NoiseConfig(_Model):
    """Laser beam noise (seed 003: points are Gaussian)."""

    sigma_range_m: float = Field(0.02, gt=0, le=1.0)
    sigma_bearing_deg: float = Field(0.25, gt=0, le=5.0)
    range_fraction: float = Field(0.0, ge=0, le=0.1)
    max_range_m: float = Field(30.0, gt=0, le=200.0, description="beams beyond are not used")


class MatcherConfig(_Model):
    method: MatcherMethod = MatcherMethod.pic
    max_iterations: int = Field(40, ge=1, le=1000)
    # convergence: the correction of every coordinate below these for one iteration
    epsilon_xy_m: float = Field(1e-4, gt=0)
    epsilon_theta_rad: float = Field(1e-4, gt=0)
    # seed 003 Alg. 1: chi-squared gate on the Mahalanobis distance, confidence alpha
    confidence: float = Field(0.95, gt=0.5, lt=1.0)
    # Euclidean association bound for ICP variants and the k-d tree search of pIC
    max_correspondence_m: float = Field(0.5, gt=0, le=10.0)
    min_inliers: int = Field(30, ge=3)
    # pIC: the k nearest reference points examined per new point (ICNN candidates)
    candidates: int = Field(4, ge=1, le=32)
    # ICP variants: reject pairs beyond this many robust sigmas (see slam.matching.icp)
    trim_factor: float = Field(3.0, gt=0)


class KeyframeConfig(_Model):
    """A scan becomes a graph node when the robot moved this much since the last node."""

    min_distance_m: float = Field(0.3, ge=0)
    min_angle_deg: float = Field(15.0, ge=0)
    max_interval_s: float = Field(10.0, gt=0)


class LocalMapConfig(_Model):
    """Scans are matched against the points of the last few keyframes."""

    keyframes: int = Field(8, ge=1, le=200)
    voxel_m: float = Field(0.05, gt=0, le=1.0)


class OdometryNoiseConfig(_Model):
    """Motion-proportional odometry noise: sigma grows with distance and rotation."""

    sigma_xy_per_m: float = Field(0.1, gt=0)
    sigma_xy_per_rad: float = Field(0.05, ge=0)
    sigma_theta_per_m: float = Field(0.05, ge=0)
    sigma_theta_per_rad: float = Field(0.1, gt=0)
    sigma_xy_min_m: float = Field(0.01, gt=0)
    sigma_theta_min_rad: float = Field(0.005, gt=0)


class LoopClosureConfig(_Model):
    enabled: bool = True
    search_radius_m: float = Field(4.0, gt=0)
    # candidate when the relative translation, reduced by search_radius_m, has D^2_M within
    # chi2_2 at this level (slam.loop_closure.LoopClosureSearch.candidates)
    candidate_confidence: float = Field(0.99, gt=0.5, lt=1.0)
    # accept when the match is compatible with the graph's guess at this level
    compatibility_confidence: float = Field(0.999, gt=0.5, lt=1.0)
    skip_recent_nodes: int = Field(20, ge=1)
    max_candidates: int = Field(3, ge=1, le=50)
    min_inliers: int = Field(60, ge=3)
    max_error_m: float = Field(0.08, gt=0)
    robust_kernel: str = Field("cauchy", pattern="^(huber|cauchy|none)$")
    robust_k: float = Field(1.0, gt=0)
    # correlative search for the loops the gated local search cannot close (large drift):
    # every global_every_nodes nodes without a local loop, the nearest eligible nodes
    # within global_radius_m are searched exhaustively in a window around the estimate
    global_every_nodes: int = Field(3, ge=0, description="0 disables the global search")
    global_radius_m: float = Field(5.0, gt=0)
    global_max_candidates: int = Field(2, ge=1, le=20)
    global_linear_window_m: float = Field(3.0, gt=0, le=20.0)
    global_angular_window_deg: float = Field(20.0, gt=0, le=180.0)
    global_min_score: float = Field(0.55, gt=0, lt=1)


class GridConfig(_Model):
    resolution_m: float = Field(0.05, gt=0.001, le=5.0)
    log_odds_hit: float = Field(0.85, gt=0)
    log_odds_miss: float = Field(0.4, gt=0)
    log_odds_min: float = Field(-2.0, lt=0)
    log_odds_max: float = Field(3.5, gt=0)
    occupied_thresh: float = Field(0.65, gt=0, lt=1)
    free_thresh: float = Field(0.196, gt=0, lt=1)
    max_range_m: float = Field(30.0, gt=0)

    @model_validator(mode="after")
    def _thresholds(self) -> GridConfig:
        if self.free_thresh >= self.occupied_thresh:
            raise ValueError("free_thresh must be below occupied_thresh")
        return self


class SlamConfig(_Model):
    noise: NoiseConfig = NoiseConfig()
    matcher: MatcherConfig = MatcherConfig()
    keyframe: KeyframeConfig = KeyframeConfig()
    local_map: LocalMapConfig = LocalMapConfig()
    odometry: OdometryNoiseConfig = OdometryNoiseConfig()
    loop_closure: LoopClosureConfig = LoopClosureConfig()
    grid: GridConfig = GridConfig()


def load_config(data: dict[str, object] | None = None) -> SlamConfig:
    """SlamConfig from a plain dict; a bad field raises ConfigError naming its path."""
    try:
        return SlamConfig.model_validate(data or {})
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"{loc}: {first['msg']}") from exc
