"""The registration test problems now live in the package
(:mod:`headrecon.registration.testing`, used by ``benchmarks/nricp.py``); re-exported for
tests that import them from here."""

from headrecon.registration.testing import (  # noqa: F401
    deformation,
    face_patch,
    farthest_points,
    head_surface,
    icosphere,
    known_similarity,
    registration_problem,
)
