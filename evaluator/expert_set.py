"""Expert sets: labelled grasp candidates the evaluator learns from.

An expert set is one Parquet file (``EXPERT_SCHEMA``): per row an object, a grasp pose in
that object's prepared world frame, a label, who gave it (``annotator``), how (``origin``)
and when (``labelled``, where known), and the 36 metrics (null where not yet computed).
The automatic reference set is labelled by the independent MuJoCo judge
(``gmd.workers.judge``): its rows carry ``origin = "reference-auto"``, ``annotator =
"gmd-mujoco-judge"`` and the judge's ``judge_success_rate``, and are never to be read as
human labels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from gmd.schema.files import staged
from gmd.schema.metrics import METRIC_NAMES, METRIC_SPECS, in_force_closure

# 1.1: labelled (when the label was given); 1.2: judge_success_rate; 1.3: scene_id
EXPERT_SET_VERSION = "1.3"
ORIGINS = ("reference-auto", "labelling-page", "import")
REFERENCE_ANNOTATOR = "gmd-mujoco-judge"


def _field(name, dtype, meaning, nullable=False, unit=""):
    return pa.field(name, dtype, nullable, metadata={"unit": unit, "meaning": meaning})


EXPERT_SCHEMA = pa.schema(
    [
        _field("object_id", pa.string(), "object id within the corpus"),
        _field("source", pa.string(), "path or URL of the object's mesh or URDF", True),
        _field("x", pa.float64(), "grasp centre, prepared world frame", unit="m"),
        _field("y", pa.float64(), "grasp centre, prepared world frame", unit="m"),
        _field("z", pa.float64(), "grasp plane height above the table", unit="m"),
        _field("phi", pa.float64(), "closing axis from +x towards +y", unit="rad"),
        _field("label", pa.int8(), "1 = good grasp, 0 = bad grasp"),
        _field("annotator", pa.string(), "who labelled it (a person, or the protocol)"),
        _field("origin", pa.string(), "how: " + "/".join(ORIGINS)),
        _field("stratum", pa.string(), "reference pool stratum, else null", True),
        _field(
            "judge_success_rate",
            pa.float64(),
            "share of the independent judge's noisy attempts that held; null = not judged",
            True,
        ),
        _field("labelled", pa.timestamp("us", tz="UTC"), "when the label was given", True),
        _field(
            "scene_id",
            pa.string(),
            "the scene the object lies in (its grasp in the scene's frame); null = alone",
            True,
        ),
    ]
    + [
        _field(m.name, pa.float64(), f"metric {m.name}; null = not computed", True, m.unit)
        for m in METRIC_SPECS.values()
    ],
    metadata={"expert_set_version": EXPERT_SET_VERSION},
)
REQUIRED = ("object_id", "x", "y", "z", "phi", "label")


class ExpertSetError(ValueError):
    """An expert-set file that cannot be used, with the reason."""


# -- the automatic reference protocol ----------------------------------------------------------

# Written down before any evaluator was trained on the judge's labels (gmd.workers.judge
# JudgeParams.success_threshold holds the number, and its reason).
POSITIVE_RULE = (
    "the independent MuJoCo judge's success rate over its noisy attempts (approach, close "
    "under the force limit, lift, hold, five tugs, a shake) is at least the threshold"
)
NEGATIVE_RULE = "every judged grasp below the threshold"
POOL_STRATA = ("force-closure", "contact", "no-contact")

# The first release's rule over five of the 36 metrics, retired as a label because every
# input is a feature of the models (they merely re-learnt it). It stays as a classifier the
# report scores against the judge, named for what it is.
RETIRED_RULE = (
    "in force closure (antipodal_angle <= atan mu), robust_success_rate >= 0.8, every shake "
    "level survived (max_shake_level = 4), twist_success = 1 and center_distance <= 0.5"
)
SHAKE_LEVELS = 4


def retired_rule_labels(metrics: dict[str, np.ndarray], friction: float) -> np.ndarray:
    """(n,) int8: the retired five-metric rule (RETIRED_RULE) on fully computed candidates,
    with the gripper's ``friction`` for force closure. Not ground truth: its inputs are the
    evaluator's own features."""
    m = {k: np.asarray(v, np.float64) for k, v in metrics.items()}
    with np.errstate(invalid="ignore"):
        positive = (
            in_force_closure(m["antipodal_angle"], friction)
            & (m["robust_success_rate"] >= 0.8)
            & (m["max_shake_level"] == SHAKE_LEVELS)
            & (m["twist_success"] == 1)
            & (m["center_distance"] <= 0.5)
        )
    return positive.astype(np.int8)


# -- files -------------------------------------------------------------------------------------


def expert_table(columns: dict[str, np.ndarray | list], metadata: dict | None = None) -> pa.Table:
    """An expert-set table from columns; missing optional columns become null."""
    n = len(columns["object_id"])
    arrays = []
    for field in EXPERT_SCHEMA:
        if field.name in columns:
            values = columns[field.name]
            if pa.types.is_floating(field.type):
                values = np.asarray(values, np.float64)
                arrays.append(pa.array(values, field.type, mask=np.isnan(values)))
            else:
                arrays.append(pa.array(values).cast(field.type))
        elif field.nullable:
            arrays.append(pa.nulls(n, field.type))
        else:
            raise ExpertSetError(f"expert set lacks the column {field.name!r}")
    schema = EXPERT_SCHEMA
    if metadata:
        schema = schema.with_metadata(
            {**EXPERT_SCHEMA.metadata, b"gmd": json.dumps(metadata).encode()}
        )
    return pa.Table.from_arrays(arrays, schema=schema)


def read_expert_set(path: str | Path) -> pa.Table:
    """Read an expert set from Parquet, or import one from CSV or foreign Parquet.

    A file only needs ``object_id, x, y, z, phi, label``; ``annotator`` defaults to the
    file name, ``origin`` to "import", metrics to null. Labels must be 0 or 1.
    """
    path = Path(path)
    if not path.is_file():
        raise ExpertSetError(f"no expert set at {path}")
    try:
        if path.suffix.lower() == ".csv":
            table = pa_csv.read_csv(path)
        elif path.suffix.lower() == ".parquet":
            table = pq.read_table(path)
        else:
            raise ExpertSetError(f"{path}: expert sets are .csv or .parquet files")
    except pa.ArrowInvalid as error:
        raise ExpertSetError(f"{path} cannot be read: {error}") from error
    missing = [c for c in REQUIRED if c not in table.column_names]
    if missing:
        raise ExpertSetError(f"{path} lacks the columns {', '.join(missing)}")
    n = table.num_rows
    columns: dict[str, object] = {}
    for name in table.column_names:
        if name in EXPERT_SCHEMA.names:
            column = table.column(name)
            if pa.types.is_floating(EXPERT_SCHEMA.field(name).type):
                try:
                    column = column.cast(pa.float64())
                except pa.ArrowInvalid as error:
                    raise ExpertSetError(f"{path}: column {name} is not numeric") from error
                columns[name] = column.to_numpy(zero_copy_only=False)
            else:
                columns[name] = column.to_pylist()
    labels = np.asarray(columns["label"])
    try:
        labels = labels.astype(np.int64)
    except (TypeError, ValueError) as error:
        raise ExpertSetError(f"{path}: labels must be 0 or 1") from error
    if not np.isin(labels, (0, 1)).all():
        raise ExpertSetError(f"{path}: labels must be 0 or 1, found {sorted(set(labels) - {0, 1})}")
    columns["label"] = labels.astype(np.int8)
    for name in ("x", "y", "z", "phi"):
        if not np.isfinite(columns[name]).all():
            raise ExpertSetError(f"{path}: column {name} has missing or non-finite values")
    columns.setdefault("annotator", [path.stem] * n)
    columns.setdefault("origin", ["import"] * n)
    bad_origin = set(columns["origin"]) - set(ORIGINS)
    if bad_origin:
        raise ExpertSetError(f"{path}: unknown origin {sorted(bad_origin)}; use {ORIGINS}")
    return expert_table(columns, expert_metadata(table) or None)


def expert_metadata(table: pa.Table) -> dict:
    """What an expert set records of itself (kind, protocol, job parameters); {} if nothing."""
    metadata = table.schema.metadata or {}
    return json.loads(metadata[b"gmd"]) if b"gmd" in metadata else {}


def expert_metrics(table: pa.Table) -> np.ndarray:
    """(n, 36) float64 metric matrix, NaN for nulls, in registry order."""
    return np.column_stack(
        [
            table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
            for name in METRIC_NAMES
        ]
    )


def write_expert_set(table: pa.Table, path: str | Path) -> Path:
    """Write an expert set to ``path``, replacing one there only once the new file is whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with staged(path, directory=False, existing="replace") as temp:
        pq.write_table(table, temp)
    return path


# Two rows are the same grasp when they agree to 0.1 mm and 1 mrad (the pool's own precision
# is far finer; labels exported and re-imported through CSV keep six decimals).
_GRASP_DECIMALS = {"x": 4, "y": 4, "z": 4, "phi": 3}


def _grasp_keys(table: pa.Table) -> list[tuple]:
    columns = [table.column("scene_id").to_pylist(), table.column("object_id").to_pylist()] + [
        np.round(table.column(name).to_numpy(zero_copy_only=False), decimals).tolist()
        for name, decimals in _GRASP_DECIMALS.items()
    ]
    return list(zip(*columns, strict=True))


def merge_expert_sets(base: pa.Table, *overrides: pa.Table) -> pa.Table:
    """``base`` with the rows of ``overrides`` (later ones win) taking precedence: a grasp
    labelled in an override keeps that label and annotator, and gets the base row's
    metrics and judge success rate where its own are null; grasps only in an override are
    added. So human labels from the labelling page or an import replace the judge's on the
    grasps they cover, and the judge's rate stays beside them for comparison.
    """
    merged = {key: row for key, row in zip(_grasp_keys(base), base.to_pylist(), strict=True)}
    for table in overrides:
        for key, row in zip(_grasp_keys(table), table.to_pylist(), strict=True):
            under = merged.get(key)
            if under is not None:
                row = {k: (under[k] if v is None else v) for k, v in row.items()}
                row["stratum"] = under["stratum"]
            merged[key] = row
    rows = list(merged.values())
    columns = {
        field.name: (
            np.array([np.nan if r[field.name] is None else r[field.name] for r in rows])
            if pa.types.is_floating(field.type)
            else [r[field.name] for r in rows]
        )
        for field in EXPERT_SCHEMA
    }
    found = expert_metadata(base)
    found["merged_overrides"] = [t.num_rows for t in overrides]
    return expert_table(columns, found)


def default_reference_path() -> Path:
    """The bundled automatic reference set (demo corpus, default gripper)."""
    return Path(__file__).with_name("reference") / "reference-demo.parquet"
