"""Registration: Procrustes (plain and trimmed), generalized Procrustes, optimal-step NICP,
correspondence, the geometric median, and PCA model building from registered meshes.

A core layer above the models (numpy, scipy, torch); trimesh is never needed here.
"""

from .build import build_model
from .correspondence import (
    ClosestPoints,
    OpenBoundary,
    SurfaceIndex,
    barycentric_interpolate,
    closest_point_on_surface,
    closest_points_on_triangles,
    transfer_vertex_data,
)
from .gpa import (
    GPAResult,
    StreamingGPAResult,
    generalized_procrustes,
    generalized_procrustes_stream,
)
from .nricp import (
    NICPConfig,
    NICPFactorCache,
    NICPResult,
    NICPState,
    cholmod_available,
    nricp,
    nricp_iter,
    stiffness_from_distance,
    surface_centroid,
)
from .procrustes import (
    SimilarityTransform,
    TrimmedProcrustes,
    procrustes,
    rigid_procrustes,
    trimmed_procrustes,
)
from .robust import geometric_median

__all__ = [
    "ClosestPoints",
    "OpenBoundary",
    "GPAResult",
    "NICPConfig",
    "NICPFactorCache",
    "NICPResult",
    "NICPState",
    "SimilarityTransform",
    "StreamingGPAResult",
    "SurfaceIndex",
    "TrimmedProcrustes",
    "barycentric_interpolate",
    "build_model",
    "cholmod_available",
    "closest_point_on_surface",
    "closest_points_on_triangles",
    "generalized_procrustes",
    "generalized_procrustes_stream",
    "geometric_median",
    "nricp",
    "nricp_iter",
    "procrustes",
    "rigid_procrustes",
    "stiffness_from_distance",
    "surface_centroid",
    "transfer_vertex_data",
    "trimmed_procrustes",
]
