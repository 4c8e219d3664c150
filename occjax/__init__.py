"""occjax: lidar object classification with explicit occlusion modelling, in JAX/Flax.

The pure-function API (ground, occlusion, sampling) and the per-frame functions that join them
(``occlude_frame``, ``process_frame``) are re-exported here; see the README.
"""

__version__ = "0.1.0"

import sys as _sys

if _sys.argv[:1] == ["-m"]:  # being imported by `python -m occjax.<tool>` (see _startup)
    from occjax import _startup

    _startup.interrupt_while_importing()

from occjax.frame import (
    SAMPLE_MODES,
    FrameOcclusion,
    FrameSettings,
    frame_key,
    occlude_frame,
    process_frame,
    sample_objects,
)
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
    BoxRays,
    Candidates,
    OccludedObject,
    OcclusionConfig,
    RayPool,
    box_rays,
    candidate_rays,
    occlude_object,
    occlude_scan,
    occluded_points,
    pack_objects,
    ray_pool,
    ray_stops,
)
from occjax.sampling import sample_masked, sample_modes, sample_points

__all__ = [
    "SAMPLE_MODES",
    "BoxRays",
    "Candidates",
    "FrameOcclusion",
    "FrameSettings",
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
    "box_rays",
    "candidate_rays",
    "fit_ground",
    "fit_ground_plane",
    "frame_key",
    "ground_height",
    "ground_mask",
    "occlude_object",
    "occlude_frame",
    "occlude_scan",
    "occluded_points",
    "pack_objects",
    "process_frame",
    "ray_pool",
    "ray_stops",
    "sample_masked",
    "sample_modes",
    "sample_objects",
    "sample_points",
]
