"""hkmatch: dense correspondences between near-isometric meshes from the heat kernel."""
from .shape import InputError, Shape, ShapeWarning, Spectrum, as_shape

__all__ = ["InputError", "Shape", "ShapeWarning", "Spectrum", "as_shape"]
