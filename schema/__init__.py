"""The on-disk GMD dataset format: conventions, Arrow schemas, shard writer and reader.

This subpackage imports nothing else of ours, so a trainer's environment needs only it.
"""

from gmd.schema.conventions import (
    grasp_corners,
    project_grasps,
    project_points,
    wrap_angle,
)
from gmd.schema.grasps import PlanarGrasps
from gmd.schema.loader import (
    GraspImageDataset,
    collate,
    grasp_targets,
    split_by_object,
    with_targets,
)
from gmd.schema.metrics import METRIC_GROUPS, METRIC_NAMES
from gmd.schema.reader import Dataset, ImageRecord, ShardImages, open_dataset
from gmd.schema.tables import GRASPS_SCHEMA, OBJECTS_SCHEMA, SCHEMA_VERSION

__all__ = [
    "GRASPS_SCHEMA",
    "METRIC_GROUPS",
    "METRIC_NAMES",
    "OBJECTS_SCHEMA",
    "SCHEMA_VERSION",
    "Dataset",
    "GraspImageDataset",
    "PlanarGrasps",
    "collate",
    "grasp_targets",
    "split_by_object",
    "with_targets",
    "ImageRecord",
    "ShardImages",
    "grasp_corners",
    "open_dataset",
    "project_grasps",
    "project_points",
    "wrap_angle",
]
