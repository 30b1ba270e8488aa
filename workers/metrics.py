"""The lazy metric store: computes any metric group for any candidates of one object, once.

Each group of the registry (``gmd.schema.metrics``) has one function here. ``MetricStore``
runs a group only for the candidates that do not have it yet, after the groups it needs,
and counts what it computed and how long it took. It is the evaluator's ``MetricSource``:
``Evaluator.decide`` asks it for groups (``group_values``) and for the fill-in
(``complete``). What the groups know of the object, and the parameters and perturbations
they run with, are in ``gmd.workers.metric_context``; ``python -m gmd.workers.metrics``
writes docs/metrics.md.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable

import numpy as np

from gmd.evaluator.decision import MatrixSource
from gmd.schema.metrics import (
    GROUP_SPECS,
    METRIC_GROUPS,
    METRIC_NAMES,
    METRIC_TO_GROUP,
    in_force_closure,
    metrics_markdown,
)
from gmd.workers.contacts import ContactResult, compute_contacts
from gmd.workers.gripper import GripperSpec
from gmd.workers.metric_context import MetricParams, ObjectContext, robust_draws, trial_noises
from gmd.workers.priori import (
    FOOTPRINT_GRID,
    PAD_GRID,
    PAD_TOLERANCE,
    PALM_GRID,
    collision_metrics,
    footprint_minor_angle,
    mass_metrics,
    pad_metrics,
    perturbed_candidates,
    shape_metrics,
)
from gmd.workers.trials import TrialParams
from gmd.workers.wrench import wrench_metrics

GroupFunction = Callable[[ObjectContext, "MetricStore", np.ndarray], dict[str, np.ndarray]]


class MetricStore:
    """Metric values of one object's candidates, filled group by group on demand.

    Parameters
    ----------
    context : ObjectContext
    contacts : ContactResult, optional, contacts already computed for all candidates
    """

    def __init__(self, context: ObjectContext, contacts: ContactResult | None = None):
        n = len(context.candidates)
        self.context = context
        self.values = {name: np.full(n, np.nan) for name in METRIC_NAMES}
        self.done = {group: np.zeros(n, dtype=bool) for group in GROUP_SPECS}
        self.points = np.full((n, 2, 3), np.nan)
        self.normals = np.full((n, 2, 3), np.nan)
        self.aux: dict[str, np.ndarray] = {}
        self.computed: Counter[str] = Counter()  # candidates per group
        self.seconds: Counter[str] = Counter()
        if contacts is not None:
            self._store(np.arange(n), contacts.metrics)
            self.points[:], self.normals[:] = contacts.points, contacts.normals
            self.done["contacts"][:] = True

    def __len__(self) -> int:
        return len(self.context.candidates)

    def compute(self, group: str, indices: Iterable[int] | np.ndarray | None = None) -> np.ndarray:
        """Compute ``group`` for the candidates among ``indices`` (default all) lacking it.

        Returns
        -------
        computed : (k,) int64, the candidates it was computed for now
        """
        if group not in GROUP_SPECS:
            raise KeyError(f"unknown metric group {group!r}")
        wanted = np.arange(len(self)) if indices is None else np.asarray(indices, np.int64)
        todo = np.unique(wanted[~self.done[group][wanted]])
        if len(todo) == 0:
            return todo
        for required in GROUP_SPECS[group].requires:
            self.compute(required, todo)
        started = time.perf_counter()
        results = GROUP_FUNCTIONS[group](self.context, self, todo)
        self.seconds[group] += time.perf_counter() - started
        self.computed[group] += len(todo)
        self._store(todo, results)
        self.done[group][todo] = True
        # A group may yield another's metrics on the way (shake runs the nominal trial):
        # keep them where that group had not run yet.
        for other, names in METRIC_GROUPS.items():
            if other != group and names[0] in results:
                fresh = todo[~self.done[other][todo]]
                mask = np.isin(todo, fresh)
                self._store(fresh, {k: results[k][mask] for k in names})
                self.done[other][fresh] = True
        return todo

    def metric(self, name: str, indices: np.ndarray | None = None) -> np.ndarray:
        """Values of one metric, computing its group first where needed."""
        self.compute(METRIC_TO_GROUP[name], indices)
        values = self.values[name]
        return values if indices is None else values[np.asarray(indices, np.int64)]

    def compute_all(self, groups: Iterable[str], indices: np.ndarray | None = None) -> None:
        """``groups`` for ``indices`` (default every candidate); shake first, as it yields
        the nominal trial too."""
        ordered = sorted(groups, key=lambda g: (g != "shake", list(GROUP_SPECS).index(g)))
        for group in ordered:
            self.compute(group, indices)

    def matrix(self, indices: np.ndarray | None = None) -> np.ndarray:
        """(k, 36) float64 metric vectors in registry order, NaN where not computed."""
        rows = slice(None) if indices is None else np.asarray(indices, np.int64)
        return np.column_stack([self.values[name][rows] for name in METRIC_NAMES])

    # -- the evaluator's MetricSource -----------------------------------------------------

    def group_values(self, group: str, indices: np.ndarray) -> dict[str, np.ndarray]:
        """Compute ``group`` where missing and return its values for ``indices``."""
        self.compute(group, indices)
        return {name: self.values[name][indices] for name in METRIC_GROUPS[group]}

    def complete(self, indices: np.ndarray) -> np.ndarray:
        """(k, 36): every group for ``indices`` (the evaluator's fill-in), as metric vectors."""
        self.compute_all(GROUP_SPECS, indices)
        return self.matrix(indices)

    def complete_until_settled(
        self, indices: np.ndarray, accept: Callable[[np.ndarray], np.ndarray]
    ) -> np.ndarray:
        """(k, 36): every metric of ``indices``, the noisy trials run one draw at a time and
        stopped for a grasp as soon as no outcome of its remaining draws changes the verdict.

        Every other group is computed first (the nominal trial and the shake sequence
        included). Before each draw, a grasp with s successes in r of N noisy trials is
        settled when ``accept`` ((m, 36) metric vectors -> (m,) bool) gives one verdict
        for its vector as it stands (the rate s/r, NaN before the first draw) and for every
        success count it can still reach, s/N to (s + N - r)/N; the slip of the trials not
        run is taken as the mean of those that were (else the nominal trial's). The slip is
        the rule's approximation: `gmd bench lazy` measures how often its labels
        differ from all N draws'. A settled grasp keeps the rate over the draws it ran
        (``aux["noisy_trials_aux"]`` says how many).
        """
        indices = np.unique(np.asarray(indices, np.int64))
        later = {"robust_trials", *_needing("robust_trials")}
        self.compute_all([g for g in GROUP_SPECS if g not in later], indices)
        todo = indices[~self.done["robust_trials"][indices]]
        if len(todo):
            started = time.perf_counter()
            ctx = self.context
            draws = trial_noises(ctx)
            outcomes = NoisyOutcomes(len(todo), len(draws))
            grasps = ctx.subset(todo)
            open_rows = np.arange(len(todo))
            for draw, noise in enumerate(draws):
                open_rows = open_rows[~self._settled(todo, open_rows, outcomes, accept)]
                if len(open_rows) == 0:
                    break
                run = ctx.run_trials(grasps.centers[open_rows], grasps.phis[open_rows], noise=noise)
                outcomes.record(draw, open_rows, run)
            self.seconds["robust_trials"] += time.perf_counter() - started
            self.computed["robust_trials"] += len(todo)
            self._store(todo, outcomes.metrics())
            self.done["robust_trials"][todo] = True
        self.compute_all(GROUP_SPECS, indices)
        return self.matrix(indices)

    def _settled(
        self,
        todo: np.ndarray,
        rows: np.ndarray,
        outcomes: NoisyOutcomes,
        accept: Callable[[np.ndarray], np.ndarray],
    ) -> np.ndarray:
        """(len(rows),) bool: whether the remaining draws can no longer change the verdict."""
        if len(rows) == 0:
            return np.zeros(0, bool)
        n_draws = outcomes.success.shape[1]
        as_is = {k: v[rows] for k, v in outcomes.metrics().items()}
        runs = outcomes.runs[rows]
        successes = np.nansum(outcomes.success[rows], axis=1)
        slip = np.where(
            np.isfinite(as_is["robust_slip_mean"]),
            as_is["robust_slip_mean"],
            self.values["lift_slip"][todo[rows]],
        )
        # Variants per grasp: the vector as it stands, then every reachable final count.
        owner, rate, slips = (
            [np.arange(len(rows))],
            [as_is["robust_success_rate"]],
            [as_is["robust_slip_mean"]],
        )
        for extra in range(n_draws + 1):
            reachable = extra <= n_draws - runs
            owner.append(np.flatnonzero(reachable))
            rate.append((successes[reachable] + extra) / n_draws)
            slips.append(slip[reachable])
        owner, rate, slips = map(np.concatenate, (owner, rate, slips))
        candidates = todo[rows][owner]
        values = {name: self.values[name][candidates] for name in METRIC_NAMES}
        values["robust_success_rate"], values["robust_slip_mean"] = rate, slips
        values.update(contrastive_values(values, self.aux["center_shift_aux"][candidates]))
        verdict = np.asarray(accept(np.column_stack([values[n] for n in METRIC_NAMES])), bool)
        accepted = np.bincount(owner, verdict, minlength=len(rows))
        variants = np.bincount(owner, minlength=len(rows))
        return (accepted == 0) | (accepted == variants)

    def known(self) -> MatrixSource:
        """What is computed so far, as a source that computes nothing more."""
        return MatrixSource(self.matrix())

    def _store(self, indices: np.ndarray, results: dict[str, np.ndarray]) -> None:
        for name, values in results.items():
            target = self.values if name in self.values else self.aux
            if name not in target:
                target[name] = np.full(len(self), np.nan)
            target[name][indices] = values


def _needing(group: str) -> set[str]:
    """The groups that need ``group``, directly or through others."""
    found: set[str] = set()
    todo = [group]
    while todo:
        wanted = todo.pop()
        for name, spec in GROUP_SPECS.items():
            if wanted in spec.requires and name not in found:
                found.add(name)
                todo.append(name)
    return found


# -- the group functions ----------------------------------------------------------------------


def _contacts(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    result = compute_contacts(ctx.mesh, ctx.subset(idx), ctx.gripper)
    store.points[idx], store.normals[idx] = result.points, result.normals
    return result.metrics


def _wrench(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    closure = store.aux["force_closure"][idx] == 1
    # The jaws push along the inward normals, the opposite of the surface normals.
    return wrench_metrics(
        store.points[idx],
        -store.normals[idx],
        closure,
        ctx.center_of_mass,
        ctx.radius,
        ctx.gripper.friction,
        ctx.metric_params.wrench(ctx.gripper),
    )


def _mass(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    return mass_metrics(ctx.subset(idx), store.points[idx], ctx.center_of_mass, ctx.radius)


def _pads(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    return pad_metrics(ctx.mesh, ctx.subset(idx), ctx.gripper, ctx.center_of_mass, ctx.mass)


def _collision(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    return collision_metrics(ctx.obstacles, ctx.subset(idx), ctx.gripper)


def _shape(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    if "minor_angle" not in store.aux:
        store.aux["minor_angle"] = np.array([footprint_minor_angle(ctx.mesh)])
    return shape_metrics(ctx.subset(idx), float(store.aux["minor_angle"][0]))


def _robust_priori(
    ctx: ObjectContext, store: MetricStore, idx: np.ndarray
) -> dict[str, np.ndarray]:
    draws = robust_draws(ctx)
    n, k = len(idx), len(draws.offsets)
    perturbed = compute_contacts(
        ctx.mesh, perturbed_candidates(ctx.subset(idx), draws.offsets), ctx.gripper
    )
    closure = perturbed.metrics["force_closure"].reshape(n, k)
    antipodal = perturbed.metrics["antipodal_angle"].reshape(n, k)
    points = perturbed.points.reshape(n, k, 2, 3)
    normals = perturbed.normals.reshape(n, k, 2, 3)
    epsilon = np.empty((n, k))
    for j in range(k):
        friction = ctx.gripper.friction * draws.friction[j]
        # The jaws push along the inward normals, the opposite of the surface normals.
        epsilon[:, j] = wrench_metrics(
            points[:, j],
            -normals[:, j],
            in_force_closure(antipodal[:, j], friction),
            ctx.center_of_mass + draws.com[j],
            ctx.radius,
            friction,
            ctx.metric_params.wrench(ctx.gripper),
        )["epsilon_quality"]
    return {"robust_force_closure": closure.mean(axis=1), "robust_epsilon": epsilon.mean(axis=1)}


def _trial(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    grasps = ctx.subset(idx)
    return ctx.run_trials(grasps.centers, grasps.phis)


def _shake(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    grasps = ctx.subset(idx)
    return ctx.run_trials(grasps.centers, grasps.phis, shake=True)


def _robust_trials(
    ctx: ObjectContext, store: MetricStore, idx: np.ndarray
) -> dict[str, np.ndarray]:
    outcomes = NoisyOutcomes(len(idx), ctx.metric_params.robust_trials)
    grasps = ctx.subset(idx)
    for draw, noise in enumerate(trial_noises(ctx)):
        run = ctx.run_trials(grasps.centers, grasps.phis, noise=noise)
        outcomes.record(draw, np.arange(len(idx)), run)
    return outcomes.metrics()


class NoisyOutcomes:
    """The outcomes of the N noisy trials of some grasps, as far as they were run.

    Attributes
    ----------
    success : (k, N) float64, 1 held, 0 dropped or invalid, NaN not run
    slip : (k, N) float64, metres, ``lift_slip`` where the trial reached the hold
    """

    def __init__(self, k: int, draws: int):
        self.success = np.full((k, draws), np.nan)
        self.slip = np.full((k, draws), np.nan)

    def record(self, draw: int, rows: np.ndarray, run: dict[str, np.ndarray]) -> None:
        self.success[rows, draw] = run["sim_success"]
        self.slip[rows, draw] = run["lift_slip"]

    @property
    def runs(self) -> np.ndarray:
        """(k,) int64, the noisy trials run for each grasp."""
        return np.isfinite(self.success).sum(axis=1)

    def metrics(self) -> dict[str, np.ndarray]:
        """The robust_trials group over the trials run (NaN for a grasp with none)."""
        runs = self.runs
        held = np.isfinite(self.slip).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return {
                # An invalid trial or one that touched the object on the way down is a failure.
                "robust_success_rate": np.where(
                    runs > 0, np.nansum(self.success, axis=1) / runs, np.nan
                ),
                "robust_slip_mean": np.where(
                    held > 0, np.nansum(self.slip, axis=1) / np.maximum(held, 1), np.nan
                ),
                "noisy_trials_aux": runs.astype(np.float64),
            }


def contrastive_values(values: dict[str, np.ndarray], center_shift: np.ndarray) -> dict:
    """The contrastive metrics from the priori and posteriori ones (arrays alike)."""
    return {
        "width_discrepancy": np.abs(values["grasp_width"] - values["final_width"]),
        "center_shift": center_shift,
        "closure_agreement": np.abs(values["robust_force_closure"] - values["robust_success_rate"]),
    }


def _contrastive(ctx: ObjectContext, store: MetricStore, idx: np.ndarray) -> dict[str, np.ndarray]:
    values = {name: column[idx] for name, column in store.values.items()}
    return contrastive_values(values, store.aux["center_shift_aux"][idx])


GROUP_FUNCTIONS: dict[str, GroupFunction] = {
    "contacts": _contacts,
    "wrench": _wrench,
    "mass": _mass,
    "pads": _pads,
    "collision": _collision,
    "shape": _shape,
    "robust_priori": _robust_priori,
    "trial": _trial,
    "shake": _shake,
    "robust_trials": _robust_trials,
    "contrastive": _contrastive,
}
assert set(GROUP_FUNCTIONS) == set(GROUP_SPECS)


def documented_parameters() -> dict[str, object]:
    """The numbers docs/metrics.md states, read from the parameters the code runs with."""
    trial, metric, gripper = TrialParams(), MetricParams(), GripperSpec()
    return {
        "pad_grid": PAD_GRID,
        "pad_tolerance_mm": f"{PAD_TOLERANCE * 1000:g}",
        "pad_radius_mm": f"{gripper.pad_radius * 1000:g}",
        "footprint_grid": FOOTPRINT_GRID,
        "palm_grid": PALM_GRID,
        "robust_samples": metric.robust_samples,
        "robust_trials": metric.robust_trials,
        "position_sigma_mm": f"{metric.position_sigma * 1000:g}",
        "angle_sigma_deg": f"{np.degrees(metric.angle_sigma):.0f}",
        "friction_range": f"({metric.friction_range[0]:g}, {metric.friction_range[1]:g})",
        "mass_range": f"({metric.mass_range[0]:g}, {metric.mass_range[1]:g})",
        "com_sigma_mm": f"{metric.com_sigma * 1000:g}",
        "approach_clearance_cm": f"{trial.approach_clearance * 100:g}",
        "approach_step_mm": f"{trial.approach_step * 1000:g}",
        "close_steps": trial.close_steps,
        "lift_cm": f"{trial.lift_height * 100:g}",
        "neighbour_tolerance_cm": f"{trial.neighbour_tolerance * 100:g}",
        "lift_steps": trial.lift_steps,
        "hold_steps": trial.hold_steps,
        "success_pct": f"{trial.success_lift_fraction * 100:g}",
        "joint_tolerance_mm": f"{trial.joint_tolerance * 1000:g}",
        "max_object_speed": f"{trial.max_object_speed:g}",
        "max_penetration_mm": f"{trial.max_penetration * 1000:g}",
        "max_lift_ratio": f"{trial.max_lift_ratio:g}",
        "shake_levels": len(trial.shake_amplitudes),
        "shake_amplitudes_cm": ", ".join(f"{a * 100:g}" for a in trial.shake_amplitudes),
        "shake_frequency": f"{trial.shake_frequency:g}",
        "twist_deg": f"{np.degrees(trial.twist_angle):.0f}",
        "held_slip_cm": f"{trial.held_slip * 100:g}",
    }


def metrics_reference() -> str:
    """docs/metrics.md: the registry's texts with the parameters' numbers."""
    return metrics_markdown(documented_parameters())


if __name__ == "__main__":
    sys.stdout.write(metrics_reference())
