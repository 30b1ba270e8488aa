"""Arrow schemas of grasps.parquet and objects.parquet, declared, never inferred, and the
one place their tables are built.

Every field carries its unit and meaning in the field metadata; the schema version is in
the schema metadata of every file, so a reader can check what it opens. ``grasp_table`` and
``object_table`` apply the format's rules (NaN is "not computed" in memory and a null on
disk, ``stage`` is dictionary-encoded, columns in schema order), so writers pass their
tables through unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from gmd.schema.metrics import METRIC_NAMES, METRIC_SPECS

# 1.1: objects.cpu_seconds. 2.0: six metrics replaced (docs/metrics.md), width is the held
# opening, objects count invalid trials and corrected widths. 2.1: grasps.noisy_trials,
# objects.n_filled_in and n_unlabelled (the fill-in budget, sequential noisy trials).
# 2.2: grasps.quality (the calibrated success probability; null in datasets before it).
# 2.3: scenes: grasps.scene_id, objects.scene_id, scene_pose and scene_resting, and the
# instance masks of images.zarr (all null or absent in a job of single objects).
SCHEMA_VERSION = "2.3"

# Stages that decide a label. ``provisional`` is the force-closure-and-sim-success rule
# used until a trained evaluator labels; ``coarse`` and ``fine`` are the evaluator's stages.
DECISION_STAGES = ("provisional", "coarse", "fine")
OBJECT_STATUSES = ("ok", "failed")


def _field(name: str, dtype: pa.DataType, unit: str, meaning: str, nullable: bool = False):
    return pa.field(name, dtype, nullable=nullable, metadata={"unit": unit, "meaning": meaning})


_GRASP_FIELDS = [
    _field("image_id", pa.int32(), "", "index of the image in this shard's images.zarr"),
    _field("object_id", pa.string(), "", "object id, a row of objects.parquet"),
    _field(
        "scene_id",
        pa.string(),
        "",
        "the scene the object lies in (with object_id, its row of objects.parquet); null "
        "for a single object",
        True,
    ),
    _field("candidate_id", pa.int64(), "", "the object's first sampled candidate of this grasp"),
    _field("u", pa.float32(), "px", "grasp centre, image column"),
    _field("v", pa.float32(), "px", "grasp centre, image row"),
    _field("angle", pa.float32(), "rad", "grasp axis from +u towards +v, in [-pi/2, pi/2)"),
    _field("width_px", pa.float32(), "px", "opening width along the grasp axis"),
    _field("jaw_px", pa.float32(), "px", "jaw (finger) size across the grasp axis"),
    _field("x", pa.float64(), "m", "grasp centre, world x"),
    _field("y", pa.float64(), "m", "grasp centre, world y"),
    _field("z", pa.float64(), "m", "grasp plane height above the table top"),
    _field("phi", pa.float64(), "rad", "grasp axis from world +x towards +y, in [-pi/2, pi/2)"),
    _field(
        "width",
        pa.float64(),
        "m",
        "opening: where the nominal trial held the object the jaw opening it held it at, "
        "else the contact distance where found, else the maximum",
    ),
    _field("label", pa.int8(), "", "1 = feasible grasp, 0 = not"),
    _field(
        "stage",
        pa.dictionary(pa.int8(), pa.string()),
        "",
        "what decided: " + "/".join(DECISION_STAGES),
    ),
    _field("p_xgb", pa.float32(), "", "fine model XGBoost probability", nullable=True),
    _field("p_svm", pa.float32(), "", "fine model SVM probability", nullable=True),
    _field(
        "quality",
        pa.float32(),
        "",
        "calibrated success probability (the evaluator's isotonic map of the fine models' "
        "mean probability); null where the fine stage did not judge the grasp",
        nullable=True,
    ),
    _field(
        "noisy_trials",
        pa.int8(),
        "",
        "noisy trials run, of robust_trials; fewer where the label was settled earlier "
        "(robust_success_rate is over those run); null where none ran",
        nullable=True,
    ),
]

GRASPS_SCHEMA = pa.schema(
    _GRASP_FIELDS
    + [
        _field(
            spec.name,
            pa.float64(),
            spec.unit,
            f"{spec.group} metric, {spec.better} is better: {spec.definition}; null = not "
            "computed (docs/metrics.md)",
            True,
        )
        for spec in METRIC_SPECS.values()
    ],
    metadata={"schema_version": SCHEMA_VERSION, "table": "grasps"},
)

OBJECTS_SCHEMA = pa.schema(
    [
        _field(
            "object_id",
            pa.string(),
            "",
            "object id, unique within the dataset (within its scene in a job of scenes)",
        ),
        _field("source", pa.string(), "", "path or URL of the mesh or URDF it came from"),
        _field(
            "scene_id",
            pa.string(),
            "",
            "the scene this row's object lies in; null for a single object",
            True,
        ),
        _field(
            "scene_pose",
            pa.list_(pa.float64(), 16),
            "m",
            "4x4 row-major, the object as prepared (pose, resting alone at the table centre) "
            "to where it settled in the scene; null for a single object",
            True,
        ),
        _field(
            "scene_resting",
            pa.bool_(),
            "",
            "whether it had come to rest when the scene's settling ended; null for a single object",
            True,
        ),
        _field("content_hash", pa.string(), "", "sha256 of the source mesh bytes", True),
        _field("scale", pa.float64(), "", "factor applied to the source mesh", True),
        _field("pose", pa.list_(pa.float64(), 16), "m", "4x4 source-to-world, row-major", True),
        _field("mass", pa.float64(), "kg", "from volume and density", True),
        _field("status", pa.string(), "", "/".join(OBJECT_STATUSES)),
        _field("error", pa.string(), "", "why it failed; null when ok", True),
        _field("n_candidates", pa.int64(), "", "candidates sampled", True),
        _field("n_unique", pa.int64(), "", "distinct grasps after centring on contacts", True),
        _field("n_positive", pa.int64(), "", "positive grasps kept", True),
        _field("n_negative", pa.int64(), "", "negative grasps kept", True),
        _field("n_filled_in", pa.int64(), "", "coarse positives fully labelled (fill-in)", True),
        _field(
            "n_unlabelled",
            pa.int64(),
            "",
            "coarse positives beyond the fill-in budget: not labelled, not kept",
            True,
        ),
        _field("n_trials", pa.int64(), "", "physics trials run", True),
        _field("n_invalid_trials", pa.int64(), "", "trials that were not data", True),
        _field("invalid_reasons", pa.string(), "", "JSON: invalid trials by reason", True),
        _field(
            "n_width_corrected", pa.int64(), "", "positives stored with the trial's width", True
        ),
        _field("seconds", pa.float64(), "s", "wall time spent on the object", True),
        _field("cpu_seconds", pa.float64(), "s", "CPU time the worker spent on it", True),
    ],
    metadata={"schema_version": SCHEMA_VERSION, "table": "objects"},
)

# Columns stored with nulls where the in-memory value is NaN ("not computed").
_NULLABLE_FLOATS = frozenset((*METRIC_NAMES, "p_xgb", "p_svm", "quality"))
# Counts held as floats in memory, NaN where there is none: a null integer on disk.
_NULLABLE_COUNTS = frozenset(("noisy_trials",))


def grasp_table(columns: Mapping[str, np.ndarray]) -> pa.Table:
    """grasps.parquet rows from in-memory columns, in ``GRASPS_SCHEMA``.

    Parameters
    ----------
    columns : one (n,) array per field of the schema (any order); metrics and fine
        probabilities NaN where not computed, ``stage`` as strings
    """
    missing = [name for name in GRASPS_SCHEMA.names if name not in columns]
    if missing:
        raise ValueError(f"grasp rows lack the columns {', '.join(missing)}")
    arrays = []
    for schema_field in GRASPS_SCHEMA:
        name, values = schema_field.name, columns[schema_field.name]
        if name == "stage":
            array = pa.array(np.asarray(values).astype(str)).dictionary_encode()
            arrays.append(array.cast(schema_field.type))
        elif name in _NULLABLE_COUNTS:
            values = np.asarray(values, np.float64)
            missing = np.isnan(values)
            counts = np.where(missing, 0, values).astype(np.int64)
            arrays.append(pa.array(counts, schema_field.type, mask=missing))
        elif name in _NULLABLE_FLOATS:
            values = np.asarray(values, np.float64)
            arrays.append(pa.array(values, schema_field.type, mask=np.isnan(values)))
        else:
            arrays.append(pa.array(values).cast(schema_field.type))
    return pa.Table.from_arrays(arrays, schema=GRASPS_SCHEMA)


@dataclass(frozen=True)
class ObjectRecord:
    """What became of one object: its row of objects.parquet (``OBJECTS_SCHEMA``, whose
    field metadata gives each one's unit and meaning). None is null: a failed object has
    only its id, source, status, error and times."""

    object_id: str
    source: str
    scene_id: str | None = None
    scene_pose: list[float] | None = None
    scene_resting: bool | None = None
    content_hash: str | None = None
    scale: float | None = None
    pose: list[float] | None = None
    mass: float | None = None
    status: str = "ok"
    error: str | None = None
    n_candidates: int | None = None
    n_unique: int | None = None
    n_positive: int | None = None
    n_negative: int | None = None
    n_filled_in: int | None = None
    n_unlabelled: int | None = None
    n_trials: int | None = None
    n_invalid_trials: int | None = None
    invalid_reasons: str | None = None
    n_width_corrected: int | None = None
    seconds: float | None = None
    cpu_seconds: float | None = None

    def __post_init__(self) -> None:
        if self.status not in OBJECT_STATUSES:
            raise ValueError(f"an object's status is one of {OBJECT_STATUSES}, not {self.status!r}")


def object_table(rows: Sequence[ObjectRecord | Mapping[str, Any]]) -> pa.Table:
    """objects.parquet rows in ``OBJECTS_SCHEMA``, one per object; absent keys are null."""
    mappings = [asdict(row) if isinstance(row, ObjectRecord) else row for row in rows]
    return pa.Table.from_pylist(
        [{name: row.get(name) for name in OBJECTS_SCHEMA.names} for row in mappings],
        schema=OBJECTS_SCHEMA,
    )
