"""Expert labelling: candidate pools, the order candidates are shown in, their pictures, and
the export of given labels as an expert set.

A pool is an expert-set Parquet file of candidates with their metrics (``gmd expert-set
reference`` writes one; its reference labels are ignored here, people label afresh). The
bundled reference set is the pool ``reference-demo``; more pools are ``*.parquet`` files in
``<data_root>/pools/``. Labels live in the job store, with annotator and time.
"""

from __future__ import annotations

import hashlib
import io
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa
import pybullet_data

from gmd.evaluator.expert_set import (
    EXPERT_SCHEMA,
    default_reference_path,
    expert_metadata,
    expert_metrics,
    expert_table,
    read_expert_set,
)
from gmd.workers.candidate_views import candidate_views
from gmd.workers.corpus import CorpusEntry, reference_corpus
from gmd.workers.objects import prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.rendering import DepthRenderer

REFERENCE_POOL = "reference-demo"
POOLS_DIR = "pools"
VIEWS = ("oblique", "top")


class PoolError(LookupError):
    """A pool or candidate that does not exist or cannot be used, with the reason."""


@dataclass(frozen=True)
class CandidatePool:
    """The candidates of one pool, in expert-set format (``EXPERT_SCHEMA``)."""

    name: str
    path: Path
    table: pa.Table
    content_hash: str

    def __len__(self) -> int:
        return self.table.num_rows

    def row(self, candidate: int) -> dict:
        if not 0 <= candidate < len(self):
            raise PoolError(f"pool {self.name} has no candidate {candidate} (0..{len(self) - 1})")
        return self.table.slice(candidate, 1).to_pylist()[0]

    def key(self, candidate: int) -> str:
        """The candidate's object and pose: a label stays attached to the same grasp even if
        the pool file is rewritten in another order."""
        row = self.row(candidate)
        pose = ";".join(f"{row[k]:.6f}" for k in ("x", "y", "z", "phi"))
        return f"{row['object_id']}|{pose}"

    def params(self) -> JobParams:
        """The job parameters the pool's metrics were computed with (default ones if the
        file does not say)."""
        recorded = expert_metadata(self.table).get("params")
        return JobParams.from_dict(recorded) if recorded else JobParams()


def pool_paths(data_root: Path) -> dict[str, Path]:
    """Every pool the server offers, by name."""
    paths = {REFERENCE_POOL: default_reference_path()}
    directory = Path(data_root) / POOLS_DIR
    if directory.is_dir():
        paths.update({p.stem: p for p in sorted(directory.glob("*.parquet"))})
    return paths


def load_pool(name: str, data_root: Path) -> CandidatePool:
    """The pool ``name``, read once per file version."""
    path = pool_paths(data_root).get(name)
    if path is None:
        raise PoolError(f"no labelling pool {name!r}")
    return _read_pool(name, str(path), path.stat().st_mtime_ns)


@lru_cache(maxsize=32)
def _read_pool(name: str, path: str, mtime_ns: int) -> CandidatePool:
    # Keyed by modification time too, so a rewritten pool file is read afresh.
    data = Path(path).read_bytes()
    return CandidatePool(name, Path(path), read_expert_set(path), hashlib.sha256(data).hexdigest())


def labelling_order(
    pool: CandidatePool, evaluator=None, seed: int = 0
) -> tuple[np.ndarray, str, np.ndarray | None]:
    """The order to show a pool's candidates in.

    With an evaluator, least sure first: the fine stage accepts when both models clear
    their thresholds, i.e. when ``margin = min(p_xgb - t_xgb, p_svm - t_svm) >= 0``, so
    ``|margin|`` is the distance to its decision and the smallest is the least sure.
    Without one (or for a pool without metrics), stratified: round robin over objects and,
    within each, over the pool's strata (or force closure where there are none), in a
    seeded order, so early labels cover every object and kind of grasp.

    Returns
    -------
    order : (n,) int64, candidate rows
    method : "uncertainty" or "stratified"
    margin : (n,) float64 per row, or None when stratified
    """
    X = expert_metrics(pool.table)
    if evaluator is not None and np.isfinite(X).any():
        p_xgb, p_svm = evaluator.fine_.model_probabilities(X)
        thresholds = evaluator.thresholds
        margin = np.minimum(p_xgb - thresholds["xgb"], p_svm - thresholds["svm"])
        return np.argsort(np.abs(margin), kind="stable"), "uncertainty", margin
    rng = np.random.default_rng(seed)
    objects = np.asarray(pool.table.column("object_id").to_pylist(), dtype=object)
    strata = pool.table.column("stratum").to_pylist()
    if all(s is None for s in strata):
        robust = pool.table.column("robust_force_closure").to_numpy(zero_copy_only=False)
        strata = np.where(robust >= 0.5, "closure", "no-closure")
    strata = np.asarray(strata, dtype=object)
    groups = [
        rng.permutation(np.flatnonzero((objects == o) & (strata == s)))
        for o in np.unique(objects)
        for s in np.unique(strata)
    ]
    groups = [g for g in groups if len(g)]
    groups = [groups[i] for i in rng.permutation(len(groups))]
    # Round robin: the k-th member of every group before any group's (k+1)-th.
    rank = np.concatenate([np.arange(len(g)) for g in groups])
    group_of = np.concatenate([np.full(len(g), i) for i, g in enumerate(groups)])
    members = np.concatenate(groups)
    return members[np.lexsort((group_of, rank))], "stratified", None


def decided_candidates(labels) -> set[int]:
    """Candidates someone accepted or rejected: a skip is not a label."""
    return {label.candidate for label in labels if label.decision != "skip"}


def next_candidate(order: np.ndarray, labels, annotator: str) -> int | None:
    """The first candidate in ``order`` nobody has accepted or rejected and this annotator
    has not skipped; None when the pool is done."""
    decided = decided_candidates(labels)
    skipped = {
        label.candidate
        for label in labels
        if label.decision == "skip" and label.annotator == annotator
    }
    for candidate in order:
        if int(candidate) not in decided and int(candidate) not in skipped:
            return int(candidate)
    return None


def export_expert_set(pool: CandidatePool, labels) -> pa.Table:
    """The accepted and rejected candidates as an expert set (``EXPERT_SCHEMA``), one row per
    annotator and candidate (their latest decision), with the pool's metrics.

    Raises
    ------
    PoolError
        when a label's candidate no longer matches the pool (the file was changed).
    """
    latest: dict[tuple[int, str], object] = {}
    for label in labels:
        if label.decision == "skip":
            latest.pop((label.candidate, label.annotator), None)
            continue
        latest[(label.candidate, label.annotator)] = label
    chosen = sorted(latest.values(), key=lambda label: label.id)
    for label in chosen:
        if label.candidate >= len(pool) or pool.key(label.candidate) != label.candidate_key:
            raise PoolError(
                f"label {label.id} was given to a candidate that pool {pool.name} no longer "
                "holds at that row; the pool file changed after labelling"
            )
    rows = pool.table.take(pa.array([label.candidate for label in chosen], pa.int64()))
    columns = {name: rows.column(name).to_pylist() for name in rows.column_names}
    for name in columns:
        if pa.types.is_floating(EXPERT_SCHEMA.field(name).type):
            columns[name] = rows.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
    columns["label"] = np.array([label.decision == "accept" for label in chosen], np.int8)
    columns["annotator"] = [label.annotator for label in chosen]
    columns["origin"] = ["labelling-page"] * len(chosen)
    columns["stratum"] = [None] * len(chosen)
    columns["labelled"] = [label.created for label in chosen]
    metadata = {"kind": "expert labels from the labelling page", "pool": pool.name}
    metadata["pool_sha256"] = pool.content_hash
    return expert_table(columns, metadata)


class CandidateViews:
    """Renders candidate pictures on one thread, which owns the EGL context, and keeps the
    prepared objects and recent pictures in memory."""

    def __init__(self, data_root: Path, size: int = 360, cached_objects: int = 8):
        self.data_root = Path(data_root).resolve()
        self.size = size
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gmd-render")
        self._renderer = None
        self._objects: OrderedDict[tuple[str, str], object] = OrderedDict()
        self._pictures: OrderedDict[tuple[str, int, str], bytes] = OrderedDict()
        self.cached_objects = cached_objects

    def close(self) -> None:
        def release():
            if self._renderer is not None:
                self._renderer.close()

        self.executor.submit(release).result()
        self.executor.shutdown()

    def _entry(self, pool: CandidatePool, row: dict):
        """The corpus entry of a pool row: its source if that lies under the data root
        (sources a server recorded are relative to it) or in pybullet_data, else the reference
        corpus's object of the same id (pools built elsewhere)."""
        demo = {entry.object_id: entry for entry in reference_corpus()}
        roots = [self.data_root, Path(pybullet_data.getDataPath()).resolve()]
        source = row.get("source")
        path = (self.data_root / source).resolve() if source else None
        if path is not None and path.is_file() and any(path.is_relative_to(r) for r in roots):
            return CorpusEntry(row["object_id"], str(path))
        if row["object_id"] in demo:
            return demo[row["object_id"]]
        raise PoolError(
            f"the mesh of {row['object_id']} (pool {pool.name}) is not under the server's data "
            "root or the reference corpus"
        )

    def _prepared(self, pool: CandidatePool, row: dict, params):
        key = (pool.content_hash, row["object_id"])
        if key not in self._objects:
            self._objects[key] = prepare_entry(self._entry(pool, row), params, None).prepared
            while len(self._objects) > self.cached_objects:
                self._objects.popitem(last=False)
        self._objects.move_to_end(key)
        return self._objects[key]

    def picture(self, pool: CandidatePool, candidate: int, view: str) -> bytes:
        """PNG bytes of one view of a candidate; call through ``executor``."""
        if view not in VIEWS:
            raise PoolError(f"no view {view!r}; views are {', '.join(VIEWS)}")
        key = (pool.content_hash, candidate, view)
        if key not in self._pictures:
            row = pool.row(candidate)
            params = pool.params()
            prepared = self._prepared(pool, row, params)
            if self._renderer is None:
                self._renderer = DepthRenderer(self.size, self.size)
            width = row.get("grasp_width")
            views = candidate_views(
                prepared.mesh,
                np.array([row["x"], row["y"], row["z"]]),
                row["phi"],
                width,
                params.gripper,
                self._renderer,
                self.size,
            )
            for name, image in views.items():
                buffer = io.BytesIO()
                image.save(buffer, format="PNG")
                self._pictures[(pool.content_hash, candidate, name)] = buffer.getvalue()
            while len(self._pictures) > 64:
                self._pictures.popitem(last=False)
        return self._pictures[key]
