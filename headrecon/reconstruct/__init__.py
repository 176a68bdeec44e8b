"""Full head from one image (paper Sec. 5): the face+ear -> head regressor, and the
reconstruction pipeline built on fitting and ear lifting; the full head from a face mesh
made elsewhere (:mod:`.complete`)."""

from .complete import CompleteConfig, Completion, complete_head
from .pipeline import Reconstruction, check_reconstruct_model, reconstruct
from .regressor import (
    HeadPrediction,
    HeadRegressor,
    RegressorConfig,
    cached_regressor,
    fit_regressor,
    load_regressor,
    save_regressor,
)

__all__ = [
    "CompleteConfig",
    "Completion",
    "HeadPrediction",
    "HeadRegressor",
    "Reconstruction",
    "RegressorConfig",
    "cached_regressor",
    "complete_head",
    "check_reconstruct_model",
    "fit_regressor",
    "load_regressor",
    "reconstruct",
    "save_regressor",
]
