"""Full head from one image (paper Sec. 5): the face+ear -> head regressor, and the
reconstruction pipeline built on fitting and ear lifting."""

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
    "HeadPrediction",
    "HeadRegressor",
    "Reconstruction",
    "RegressorConfig",
    "cached_regressor",
    "check_reconstruct_model",
    "fit_regressor",
    "load_regressor",
    "reconstruct",
    "save_regressor",
]
