"""headrecon: 3D morphable models of the human head.

Combines face and head 3DMMs (Ploumpis et al., "Combining 3D Morphable Models: A Large
scale Face-and-Head Model", CVPR 2019) and reconstructs full heads from single images.

``import headrecon`` needs only numpy and torch; OpenCV, pyrender, onnxruntime, h5py and
trimesh are imported by the modules that use them.
"""

from . import io
from .blendshapes import Blendshapes
from .errors import (
    FileFormatError,
    HeadreconError,
    InvalidInputError,
    NonFiniteError,
    ShapeMismatchError,
    TopologyError,
)
from .landmarks import IBUG68, LandmarkSet
from .mesh import Mesh
from .model import Model, ModelInfo
from .morphable import MorphableModel
from .pca import PCAModel, fit_pca, fit_pca_stream
from .shape_source import ShapeSource

__version__ = "0.1.0"

__all__ = [
    "Blendshapes",
    "FileFormatError",
    "HeadreconError",
    "IBUG68",
    "InvalidInputError",
    "LandmarkSet",
    "Mesh",
    "Model",
    "ModelInfo",
    "MorphableModel",
    "NonFiniteError",
    "PCAModel",
    "ShapeMismatchError",
    "ShapeSource",
    "TopologyError",
    "fit_pca",
    "fit_pca_stream",
    "io",
    "__version__",
]
