"""occjax: lidar object classification with explicit occlusion modelling, in JAX/Flax.

The pure-function API (ground, occlusion, sampling) is re-exported here; see the README.
"""

__version__ = "0.1.0"

from occjax.ground import (
    GroundConfig,
    PlaneGround,
    PolarGround,
    fit_ground,
    fit_ground_plane,
    ground_height,
    ground_mask,
)
from occjax.occlusion import (
    SOURCE_MEASURED,
    SOURCE_OBSTACLE,
    SOURCE_SELF,
    Candidates,
    OccludedObject,
    OcclusionConfig,
    RayPool,
    candidate_rays,
    occlude_object,
    occlude_scan,
    occlude_scan_sized,
    occluded_points,
    ray_pool,
    ray_stops,
    sized_config,
)
from occjax.sampling import sample_masked, sample_points

__all__ = [
    "Candidates",
    "GroundConfig",
    "OccludedObject",
    "OcclusionConfig",
    "PlaneGround",
    "PolarGround",
    "RayPool",
    "SOURCE_MEASURED",
    "SOURCE_OBSTACLE",
    "SOURCE_SELF",
    "__version__",
    "candidate_rays",
    "fit_ground",
    "fit_ground_plane",
    "ground_height",
    "ground_mask",
    "occlude_object",
    "occlude_scan",
    "occlude_scan_sized",
    "occluded_points",
    "ray_pool",
    "ray_stops",
    "sample_masked",
    "sample_points",
    "sized_config",
]
