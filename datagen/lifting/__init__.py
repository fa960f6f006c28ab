"""Lifting 2D annotations to 3D: object points and the pure-geometry box generators.

Pure functions over numpy arrays (camera frame of ARCHITECTURE.md: x right, y down, z forward,
metres). Every random choice draws from the ``rng`` passed in.
"""

from datagen.lifting.baseline import fit_tight_pca_baseline
from datagen.lifting.config import BaselineConfig, ObjectPointsConfig, RansacPcaConfig
from datagen.lifting.object_points import (
    ObjectPoints,
    adaptive_erosion_radius,
    clean_points,
    erode_mask_adaptive,
    extract_object_points,
    mahalanobis_sq,
    sample_anchors,
)
from datagen.lifting.ransac_pca import FitResult, fit_ransac_pca, footprint_box, rectangle_fit_scores

__all__ = [
    "BaselineConfig",
    "FitResult",
    "ObjectPoints",
    "ObjectPointsConfig",
    "RansacPcaConfig",
    "adaptive_erosion_radius",
    "clean_points",
    "erode_mask_adaptive",
    "extract_object_points",
    "fit_ransac_pca",
    "fit_tight_pca_baseline",
    "footprint_box",
    "mahalanobis_sq",
    "rectangle_fit_scores",
    "sample_anchors",
]
