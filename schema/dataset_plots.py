"""The per-dataset plots' numbers and figures: label balance, grasps per object and metric
distributions, counted over distinct grasps and drawn on the matplotlib figures given.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from gmd.schema.drawing import NEGATIVE, POSITIVE
from gmd.schema.metrics import METRIC_NAMES, METRIC_SPECS
from gmd.schema.reader import Dataset
from gmd.schema.tables import DECISION_STAGES

# Above this many objects one bar per object is unreadable: plot their distribution instead.
MAX_OBJECT_BARS = 60


def _distinct_grasps(table: pa.Table) -> pa.Table:
    """One row per grasp: grasps.parquet has one per (image, grasp)."""
    # Every grasp is repeated once per image of its object with the same world, label and
    # metric columns; counted by row it would weigh n_views times (and objects with more
    # views more). The first row of each (object_id, candidate_id) stands for the grasp.
    rows = table.append_column("_row", pa.array(np.arange(table.num_rows, dtype=np.int64)))
    first = rows.group_by(["object_id", "candidate_id"], use_threads=False).aggregate(
        [("_row", "min")]
    )
    return table.take(np.sort(first.column("_row_min").to_numpy()))


def summarise(ds: Dataset) -> tuple[dict[str, Any], pa.Table]:
    """The numbers of ``gmd.schema.preview.dataset_summary`` for an open dataset, and the
    distinct grasps they were counted over (grasps.parquet's columns, one row per grasp)."""
    rows = ds.grasps()
    grasps = _distinct_grasps(rows)
    labels = grasps.column("label").to_numpy()
    stages = pc.cast(grasps.column("stage"), pa.string()).to_numpy(zero_copy_only=False)
    present = set(stages.tolist())
    order = [s for s in DECISION_STAGES if s in present] + sorted(present - set(DECISION_STAGES))
    objects = ds.objects()
    object_ids = objects.column("object_id").to_pylist()
    # Counted by bincount over object rows, not by a mask per object: a corpus has
    # thousands of objects and a dataset millions of grasps.
    grasp_rows = pc.fill_null(
        pc.index_in(grasps.column("object_id"), value_set=objects.column("object_id")), -1
    ).to_numpy()
    known = grasp_rows >= 0
    positives = np.bincount(grasp_rows[known & (labels == 1)], minlength=len(object_ids))
    negatives = np.bincount(grasp_rows[known & (labels == 0)], minlength=len(object_ids))
    per_object = [
        {
            "object_id": object_id,
            "shard_id": shard_id,
            "status": status,
            "positives": int(positives[k]),
            "negatives": int(negatives[k]),
        }
        for k, (object_id, shard_id, status) in enumerate(
            zip(
                object_ids,
                objects.column("shard_id").to_pylist(),
                objects.column("status").to_pylist(),
                strict=True,
            )
        )
    ]
    metrics, skipped = {}, []
    for name in METRIC_NAMES:
        values = grasps.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        finite = np.isfinite(values)  # nulls arrive as NaN
        if not finite.any():
            skipped.append(name)
            continue
        metrics[name] = {
            "unit": METRIC_SPECS[name].unit,
            "positives": int((finite & (labels == 1)).sum()),
            "negatives": int((finite & (labels == 0)).sum()),
        }
    summary = {
        "grasp_rows": rows.num_rows,
        "grasps": int(len(labels)),
        "positives": int((labels == 1).sum()),
        "negatives": int((labels == 0).sum()),
        "stages": {
            stage: {
                "positives": int(((stages == stage) & (labels == 1)).sum()),
                "negatives": int(((stages == stage) & (labels == 0)).sum()),
            }
            for stage in order
        },
        "objects": per_object,
        "metrics": metrics,
        "skipped_metrics": skipped,
    }
    return summary, grasps


def _rgb(color: tuple[int, int, int]) -> tuple[float, ...]:
    return tuple(c / 255 for c in color)


def plot_label_balance(figure, summary: dict[str, Any]):
    """Bars of positives and negatives, overall and per decision stage, on ``figure``."""
    groups = {"all": summary, **summary["stages"]}
    figure.set_size_inches(max(4.0, 1.6 * len(groups) + 1.5), 3.8)
    ax = figure.add_subplot()
    x = np.arange(len(groups))
    for offset, key, color in ((-0.2, "positives", POSITIVE), (0.2, "negatives", NEGATIVE)):
        bars = ax.bar(
            x + offset, [g[key] for g in groups.values()], 0.4, color=_rgb(color), label=key
        )
        ax.bar_label(bars, fontsize=8)
    ax.set_xticks(x, [f"{name}\nstage" if name != "all" else name for name in groups])
    ax.set_ylabel("grasps")
    ax.set_title(
        f"label balance: {summary['grasps']} distinct grasps ({summary['grasp_rows']} rows)"
    )
    ax.legend(frameon=False)
    ax.margins(y=0.12)
    figure.tight_layout()
    return figure


def plot_objects(figure, summary: dict[str, Any]):
    """Positives and negatives of every object on ``figure``: one bar each, or a histogram
    over objects above ``MAX_OBJECT_BARS`` of them."""
    objects = summary["objects"]
    failed = sum(o["status"] != "ok" for o in objects)
    empty = sum(o["positives"] + o["negatives"] == 0 for o in objects)
    title = f"grasps per object: {len(objects)} objects, {failed} failed, {empty} with no grasps"
    positives = np.array([o["positives"] for o in objects])
    negatives = np.array([o["negatives"] for o in objects])
    if len(objects) <= MAX_OBJECT_BARS:
        figure.set_size_inches(7.5, max(2.5, 0.28 * len(objects) + 1.3))
        ax = figure.add_subplot()
        y = np.arange(len(objects))
        ax.barh(y - 0.2, positives, 0.4, color=_rgb(POSITIVE), label="positives")
        ax.barh(y + 0.2, negatives, 0.4, color=_rgb(NEGATIVE), label="negatives")
        names = [o["object_id"] + (" (failed)" if o["status"] != "ok" else "") for o in objects]
        ax.set_yticks(y, names, fontsize=7)
        ax.invert_yaxis()  # dataset order, top to bottom
        ax.set_xlabel("grasps")
    else:
        figure.set_size_inches(7.5, 4.0)
        ax = figure.add_subplot()
        edges = np.histogram_bin_edges(np.concatenate([positives, negatives]), bins=30)
        for counts, key, color in (
            (positives, "positives", POSITIVE),
            (negatives, "negatives", NEGATIVE),
        ):
            ax.hist(counts, edges, color=_rgb(color), alpha=0.5, label=key)
        ax.set_xlabel("grasps of one object")
        ax.set_ylabel("objects")
    ax.set_title(title, fontsize=10)
    ax.legend(frameon=False, fontsize=8)
    figure.tight_layout()
    return figure


def _bin_edges(values: np.ndarray) -> tuple[np.ndarray, bool]:
    """Shared histogram edges for one metric, and whether outliers were clipped into them.

    Few integer values (0/1 flags, contact counts, shake levels) get one bin per integer;
    others 30 bins over their range, or over the 0.5-99.5th percentiles where the full range
    is more than three times wider, so that a few extreme values do not squeeze everything
    else into one bar.
    """
    unique = np.unique(values)
    if len(unique) <= 12 and np.all(unique == np.round(unique)):
        return np.arange(unique[0] - 0.5, unique[-1] + 1.0), False
    if unique[-1] <= unique[0]:
        return np.array([unique[0] - 0.5, unique[0] + 0.5]), False
    low, high = np.percentile(values, [0.5, 99.5])
    if high > low and unique[-1] - unique[0] > 3 * (high - low):
        return np.linspace(low, high, 31), True
    return np.linspace(unique[0], unique[-1], 31), False


def plot_metrics(figure, summary: dict[str, Any], grasps: pa.Table):
    """One histogram per metric with values on ``figure``, positives against negatives;
    the metrics without values are named under them."""
    names = list(summary["metrics"])
    skipped = summary["skipped_metrics"]
    columns = 6
    rows = max(1, math.ceil(len(names) / columns))
    figure.set_size_inches(2.6 * columns, 2.1 * rows + 1.1)
    labels = grasps.column("label").to_numpy()
    for k, name in enumerate(names):
        ax = figure.add_subplot(rows, columns, k + 1)
        values = grasps.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        finite = np.isfinite(values)
        edges, clipped = _bin_edges(values[finite])
        for label, key, color in ((1, "positives", POSITIVE), (0, "negatives", NEGATIVE)):
            mine = values[finite & (labels == label)]
            if not len(mine):
                continue
            # Each label normalised to its own values: coarse negatives often lack a
            # metric, so raw counts would compare the pipeline, not the grasps.
            # One filled outline per histogram, not a rectangle per bar: 36 panels of
            # bars took seconds to lay out and draw.
            ax.hist(
                np.clip(mine, edges[0], edges[-1]),
                edges,
                weights=np.full(len(mine), 1 / len(mine)),
                histtype="stepfilled",
                color=_rgb(color),
                alpha=0.5,
                label=f"{key[:3]} n={len(mine)}",
            )
        unit = METRIC_SPECS[name].unit
        ax.set_title(f"{name} [{unit}]" + (" *" if clipped else ""), fontsize=8)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5, frameon=False)
    figure.suptitle(
        "metric distributions, positives (green) against negatives (red): distinct grasps, "
        "each label's histogram sums to 1; * = range clipped to the 0.5-99.5th percentiles",
        fontsize=9,
    )
    note = "skipped, no values: " + ", ".join(skipped) if skipped else "no metric skipped"
    figure.text(0.01, 0.005, note, fontsize=7, va="bottom", wrap=True)
    # Fixed margins in inches rather than tight_layout, which measured every tick label of
    # 36 panels (seconds); room for the title above and two lines of skipped names below.
    height = figure.get_figheight()
    figure.subplots_adjust(
        left=0.03, right=0.99, bottom=0.75 / height, top=1 - 0.6 / height, wspace=0.3, hspace=0.75
    )
    return figure
