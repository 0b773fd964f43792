"""Garments: the `Garment` record, a procedural two-layer generator and a mesh importer."""

from mfjax.garments.garment import CATEGORIES, KEYPOINTS, Garment
from mfjax.garments.io import GarmentError, infer_keypoints, load_garment, save_garment_obj
from mfjax.garments.outline import NUM_PARAMS, PARAM_NAMES, SUBTYPES
from mfjax.garments.procedural import (DEFAULT_RESOLUTION, build_garment, sample_garments,
                                       sample_params)

__all__ = [
    "CATEGORIES", "KEYPOINTS", "Garment", "NUM_PARAMS", "PARAM_NAMES", "SUBTYPES",
    "DEFAULT_RESOLUTION", "build_garment", "sample_garments", "sample_params",
    "GarmentError", "infer_keypoints", "load_garment", "save_garment_obj",
]
