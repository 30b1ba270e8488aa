"""The metric registry: the 36 hybrid metrics, their groups, units, directions and definitions.

One place for the contract between the pipeline, the dataset columns, the evaluator and the
docs; ``docs/metrics.md`` is generated from it with the numbers of the trial and metric
parameters (``python -m gmd.workers.metrics``). The computations live in
``gmd.workers.metrics``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

HIGHER, LOWER, NEITHER = "higher", "lower", "neither"


@dataclass(frozen=True)
class MetricSpec:
    """One metric: a float per candidate (booleans as 0/1), null where not computed."""

    name: str
    group: str
    unit: str
    better: str  # HIGHER, LOWER or NEITHER
    definition: str
    reference: str = ""


@dataclass(frozen=True)
class GroupSpec:
    """One computation that yields several metrics at once; the evaluator pays it once."""

    name: str
    kind: str  # priori, posteriori or contrastive
    requires: tuple[str, ...]  # groups whose results it reads
    method: str
    metrics: tuple[MetricSpec, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.metrics)


def _group(name, kind, method, rows, requires=()) -> GroupSpec:
    metrics = tuple(MetricSpec(row[0], name, *row[1:]) for row in rows)
    return GroupSpec(name, kind, tuple(requires), method, metrics)


NGUYEN = "Nguyen, Constructing force-closure grasps, IJRR 1988"
FERRARI_CANNY = "Ferrari & Canny, Planning optimal grasps, ICRA 1992"
DEXNET2 = "Mahler et al., Dex-Net 2.0, RSS 2017"
GRASPNET = "Fang et al., GraspNet-1Billion, CVPR 2020"
EPPNER = "Eppner et al., ACRONYM, ICRA 2021"
JACQUARD = "Depierre et al., Jacquard, IROS 2018"
CHEN_BURDICK = "Chen & Burdick, Finding antipodal point grasps on irregularly shaped objects, 1993"
SOFT_FINGER = "Howe & Cutkosky, Practical force-motion models for sliding manipulation, 1996"
MILLER = "Miller & Allen, GraspIt!, 2004 (collision-free approach)"
OURS = "ours"

# Ordered by group, priori, posteriori, contrastive; the order is the column order of
# grasps.parquet.
GROUPS: tuple[GroupSpec, ...] = (
    _group(
        "contacts",
        "priori",
        "Each jaw casts one ray along the closing axis `a = (cos φ, sin φ, 0)` in the grasp "
        "plane, inward from its open position `c ∓ a·w_max/2`; the first hits are the contacts "
        "`p1`, `p2` with outward face normals `n1`, `n2` (trimesh ray casting, Embree).",
        [
            (
                "contact_found",
                "0/1",
                HIGHER,
                "both rays hit a front face and `t1 + t2 ≤ w_max` (the object fits inside the "
                "opening); a back face first means the jaw started inside the object",
                OURS,
            ),
            ("grasp_width", "m", NEITHER, "`|p2 − p1|`", OURS),
            (
                "antipodal_angle",
                "rad",
                LOWER,
                "`max(∠(−n1, a), ∠(n2, a))`, the worst angle between an inward normal and the "
                "closing axis; with both contacts on the closing line the grasp is in force "
                "closure exactly when it is at most `atan μ` (`in_force_closure`)",
                CHEN_BURDICK,
            ),
            (
                "normal_opposition",
                "rad",
                LOWER,
                "`∠(−n1, n2)`, the angle between the two inward normals: 0 for parallel faces "
                "however oblique to the axis (the jaws turn the object until they align), "
                "large for a wedge that squeezes out",
                NGUYEN,
            ),
        ],
    ),
    _group(
        "wrench",
        "priori",
        "Soft-finger contacts: each contact's friction cone is an m-sided pyramid "
        "circumscribing the true cone (so every force-closure grasp keeps the origin inside), "
        "with torsional friction `±γ f_n` about the normal; primitive wrenches "
        "`w = [f, (r × f + τ n)/ρ]` about the centre of mass, ρ the object's radius. The grasp "
        "wrench space (GWS) is the convex hull of both contacts' primitives. Computed in one "
        "batch for all candidates from the fixed face lattice of each contact's wrench prism "
        "(`gmd.workers.wrench`), checked against qhull.",
        [
            (
                "epsilon_quality",
                "1",
                HIGHER,
                "radius of the largest origin-centred ball inside the GWS "
                "(`min` over facets of their distance to the origin); 0 where force closure "
                "fails",
                FERRARI_CANNY,
            ),
            (
                "wrench_volume",
                "1",
                HIGHER,
                "6-D volume of the GWS; 0 where force closure fails (the GWS then does not "
                "enclose the origin)",
                "Li & Sastry, Task-oriented optimal grasping, 1988",
            ),
        ],
        requires=("contacts",),
    ),
    _group(
        "mass",
        "priori",
        "Where the grasp sits against the object's centre of mass `g` (uniform density) and "
        "radius ρ (largest vertex distance from `g`).",
        [
            ("com_offset", "m", LOWER, "distance of `g` from the closing line `c + t a`", DEXNET2),
            ("center_distance", "1", LOWER, "`|(p1 + p2)/2 − g| / ρ`; null without contact", OURS),
        ],
        requires=("contacts",),
    ),
    _group(
        "pads",
        "priori",
        "A {pad_grid} × {pad_grid} grid of rays over each jaw's pad (finger width × the "
        "finger's length below and above the grasp plane) cast along the closing axis from "
        "the open jaw; the pad stops at its nearest hit, and rays whose hit lies within "
        "{pad_tolerance_mm} mm of that stop are in contact.",
        [
            ("pad_occupancy", "1", HIGHER, "fraction of both pads' rays in contact", OURS),
            (
                "pad_normal_spread",
                "1",
                LOWER,
                "`1 − |mean unit normal|` over the rays in contact, averaged over the two pads "
                "(0 = flat patch); null when a pad touches nothing",
                OURS,
            ),
            (
                "torsional_margin",
                "1",
                HIGHER,
                "`1 − M·9.81·|(g − c)·b| / T`: the gravity torque about the closing line (`b` "
                "the horizontal unit vector across `a`, `M` the mass) against the torque the "
                "pads' friction resists, `T = Σ_pads μ·F·max(r̄, r_pad)` with `F` the force "
                "limit, `r̄` the mean distance of a pad's touching rays from the closing line "
                "and `r_pad` the soft pad's radius ({pad_radius_mm} mm); ≤ 0: the object turns "
                "out of the grasp; null when a pad touches nothing",
                SOFT_FINGER,
            ),
        ],
        requires=("contacts",),
    ),
    _group(
        "collision",
        "priori",
        "The open hand descends vertically onto the grasp pose, so each finger and the "
        "palm sweep the column above their footprint: a {footprint_grid} × "
        "{footprint_grid} ray grid over each finger's footprint and a {palm_grid} × "
        "{palm_grid} grid over the palm's find the highest surface below them (the table "
        "is z = 0). In a scene the surface is the object's and its neighbours': a "
        "neighbour under a finger counts as the object does.",
        [
            (
                "approach_clearance",
                "m",
                HIGHER,
                "`min` over both fingers (tip height at the grasp pose − highest surface under "
                "the finger) and the palm (its underside − highest surface under it); negative "
                "= the hand touches the object or the table on the way down, which ends the "
                "trial (`approach_collision`)",
                MILLER,
            ),
            (
                "palm_clearance",
                "m",
                HIGHER,
                "the palm's underside at the grasp pose − the highest surface under the palm: "
                "how far the object's top lies below the hand there (at least the reach margin "
                "where the grasp plane follows the top)",
                OURS,
            ),
        ],
    ),
    _group(
        "shape",
        "priori",
        "Area-weighted principal axes of the object's footprint (triangle centroids "
        "projected on the table).",
        [
            (
                "axis_alignment",
                "1",
                HIGHER,
                "`|cos(φ − φ_minor)|`: 1 when closing across the footprint's short side",
                OURS,
            ),
        ],
    ),
    _group(
        "robust_priori",
        "priori",
        "K = {robust_samples} perturbations of each grasp (x, y ~ N(0, {position_sigma_mm} "
        "mm), φ ~ N(0, {angle_sigma_deg}°)), each with a friction factor ~ U{friction_range} "
        "and a centre-of-mass offset ~ N(0, {com_sigma_mm} mm) per axis; the same K draws "
        "for every candidate of an object, from the job seed; contacts are recomputed for "
        "each.",
        [
            (
                "robust_force_closure",
                "1",
                HIGHER,
                "fraction of the pose-perturbed grasps in force closure at the nominal μ",
                DEXNET2,
            ),
            (
                "robust_epsilon",
                "1",
                HIGHER,
                "mean `epsilon_quality` over the K perturbations, each with its own pose, "
                "friction and centre of mass (0 for a perturbed grasp out of force closure): "
                "Dex-Net 2.0's robust ε",
                DEXNET2,
            ),
        ],
    ),
    _group(
        "trial",
        "posteriori",
        "One PyBullet trial with the parametric gripper, from a saved world state; the "
        "object collides through its convex decomposition. The approach: the open hand "
        "starts with its finger tips {approach_clearance_cm} cm above the object's top at "
        "the grasp's x, y and φ and is swept straight down to the grasp pose in steps of at "
        "most {approach_step_mm} mm, asking PyBullet's collision detection at each whether a "
        "finger or the palm touches the object or the table; a touch ends the trial as a "
        "failure. Then it closes under velocity control limited to the force limit "
        "({close_steps} steps), lifts {lift_cm} cm ({lift_steps} steps) and holds "
        "({hold_steps} steps), 1/240 s steps. Pad friction is the gripper's μ, with the "
        "soft-finger torsional limit μ·r_pad·f_n (Bullet's spinning friction). A trial is "
        "invalid, not data, when a finger stands more than {joint_tolerance_mm} mm beyond "
        "its joint's range, the object moves faster than {max_object_speed} m/s, a finger "
        "sinks more than {max_penetration_mm} mm into it, or it rises more than "
        "{max_lift_ratio} times the hand: its outputs are null and `sim_success` is 0; the "
        "objects table counts trials and invalid trials per object. In a scene every "
        "neighbour is a free body of the world: the approach starts above the highest of "
        "them and fails on touching one, and a trial in which a neighbour moved more than "
        "{neighbour_tolerance_cm} cm (dragged or lifted with the object) is a failure.",
        [
            (
                "sim_success",
                "0/1",
                HIGHER,
                "after the hold the object has risen ≥ {success_pct} % of the lift, touches "
                "both fingers and not the table",
                JACQUARD,
            ),
            ("lift_ratio", "1", HIGHER, "object rise / hand rise over lift and hold", OURS),
            (
                "final_width",
                "m",
                NEITHER,
                "finger gap after closing (PyBullet's collision margin adds ~1 mm a side): the "
                "jaw opening at which the hand holds the object, the width a dataset stores",
                OURS,
            ),
            ("close_displacement", "m", LOWER, "object's xy displacement during closing", OURS),
            ("close_rotation", "rad", LOWER, "object's rotation during closing", OURS),
            (
                "lift_slip",
                "m",
                LOWER,
                "change of the object's position in the hand frame, closed → end of hold",
                OURS,
            ),
            (
                "lift_rotation",
                "rad",
                LOWER,
                "change of its orientation in the hand frame over the same time",
                OURS,
            ),
            (
                "contact_points",
                "count",
                HIGHER,
                "finger–object contact points at the end of the hold",
                OURS,
            ),
            (
                "normal_force_balance",
                "1",
                HIGHER,
                "`1 − |F_l − F_r|/(F_l + F_r)` of the fingers' normal forces; null without contact",
                OURS,
            ),
            (
                "friction_utilization",
                "1",
                LOWER,
                "tangential / (μ × normal) contact force; near 1 the grasp is about to slip; "
                "null without contact",
                OURS,
            ),
            (
                "approach_collision",
                "0/1",
                LOWER,
                "a finger or the palm touched the object or the table on the way down (the "
                "trial's other outputs are then null)",
                MILLER,
            ),
        ],
    ),
    _group(
        "shake",
        "posteriori",
        "The nominal trial, then, while held: a translational shake along x and y at rising "
        "amplitude ({shake_levels} levels: {shake_amplitudes_cm} cm at {shake_frequency} Hz, "
        "one period per axis); if it held through every level, a twist to {twist_deg}° and "
        "back about the vertical, then about the closing axis. Held = both fingers touch the "
        "object and it moved < {held_slip_cm} cm in the hand.",
        [
            (
                "shake_rotation",
                "rad",
                LOWER,
                "object's rotation in the hand over the shake, to the last level it survived; "
                "null if the trial dropped it",
                EPPNER,
            ),
            (
                "shake_slip",
                "m",
                LOWER,
                "object's displacement in the hand over the shake; null if the trial dropped it",
                EPPNER,
            ),
            ("twist_success", "0/1", HIGHER, "held after both twists", OURS),
            (
                "max_shake_level",
                "level",
                HIGHER,
                "shake levels survived, 0–{shake_levels} (0 when the trial dropped the object)",
                EPPNER,
            ),
        ],
    ),
    _group(
        "robust_trials",
        "posteriori",
        "N = {robust_trials} trials with noise, the same N draws for every candidate of an "
        "object: grasp pose (x, y ~ N(0, {position_sigma_mm} mm), φ ~ N(0, "
        "{angle_sigma_deg}°)), pad friction × U{friction_range} and mass × U{mass_range}. An "
        "invalid noisy trial counts as a failure.",
        [
            (
                "robust_success_rate",
                "1",
                HIGHER,
                "fraction of the noisy trials run that succeed (a job stops them once they "
                "cannot change the label; grasps.parquet `noisy_trials` says how many ran)",
                DEXNET2,
            ),
            ("robust_slip_mean", "m", LOWER, "mean `lift_slip` over the noisy trials", OURS),
        ],
    ),
    _group(
        "contrastive",
        "contrastive",
        "Priori predictions against what the trials did.",
        [
            ("width_discrepancy", "m", LOWER, "`|grasp_width − final_width|`", OURS),
            (
                "center_shift",
                "m",
                LOWER,
                "distance, in the object's frame, between the grasp centre before the trial "
                "and the hand's centre after closing (how far the object was pushed)",
                OURS,
            ),
            (
                "closure_agreement",
                "1",
                LOWER,
                "`|robust_force_closure − robust_success_rate|`: 0 when analysis and "
                "simulation agree",
                OURS,
            ),
        ],
        requires=("contacts", "trial", "robust_priori", "robust_trials"),
    ),
)

GROUP_SPECS: dict[str, GroupSpec] = {group.name: group for group in GROUPS}
METRIC_GROUPS: dict[str, tuple[str, ...]] = {group.name: group.names for group in GROUPS}
METRIC_SPECS: dict[str, MetricSpec] = {m.name: m for group in GROUPS for m in group.metrics}
PRIORI_GROUPS = tuple(g.name for g in GROUPS if g.kind == "priori")
POSTERIORI_GROUPS = tuple(g.name for g in GROUPS if g.kind == "posteriori")
CONTRASTIVE_GROUPS = tuple(g.name for g in GROUPS if g.kind == "contrastive")
METRIC_NAMES: tuple[str, ...] = tuple(METRIC_SPECS)
METRIC_TO_GROUP: dict[str, str] = {m.name: m.group for m in METRIC_SPECS.values()}
GROUP_ALIASES = {
    "all": tuple(GROUP_SPECS),
    "priori": PRIORI_GROUPS,
    "posteriori": POSTERIORI_GROUPS,
}

assert len(METRIC_NAMES) == 36 and len(set(METRIC_NAMES)) == 36
assert len(PRIORI_GROUPS) == 7 and sum(len(METRIC_GROUPS[g]) for g in PRIORI_GROUPS) == 16


def resolve_groups(spec: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Group names from ``"priori"``, ``"all"``, a group name, or a comma list of these.

    The result is in registry order and includes every group a requested one requires.
    """
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    wanted: set[str] = set()
    for item in (i.strip() for i in items):
        if not item:
            continue
        if item in GROUP_ALIASES:
            wanted.update(GROUP_ALIASES[item])
        elif item in GROUP_SPECS:
            wanted.add(item)
        else:
            known = ", ".join([*GROUP_ALIASES, *GROUP_SPECS])
            raise ValueError(f"unknown metric group {item!r}; choose from {known}")
    pending = list(wanted)
    while pending:
        for required in GROUP_SPECS[pending.pop()].requires:
            if required not in wanted:
                wanted.add(required)
                pending.append(required)
    return tuple(g for g in GROUP_SPECS if g in wanted)


def in_force_closure(antipodal_angle: np.ndarray, friction: float) -> np.ndarray:
    """Force closure of two-contact grasps whose contacts lie on their closing line (as the
    contacts group finds them): both inward normals inside the friction cone of the axis,
    i.e. ``antipodal_angle <= atan(friction)`` (Nguyen 1988); False without contacts.

    Not a metric of its own: it is a function of ``antipodal_angle``.
    """
    with np.errstate(invalid="ignore"):
        return np.asarray(antipodal_angle, np.float64) <= np.arctan(friction)


def metrics_markdown(parameters: Mapping[str, object]) -> str:
    """The metric reference page, generated so the docs cannot drift from the code.

    ``parameters`` fills the numbers the texts name (``{lift_cm}``, ...) from the trial,
    metric and gripper parameters themselves: ``gmd.workers.metrics.documented_parameters``.
    """
    lines = [
        "# Metrics",
        "",
        "<!-- generated by `python -m gmd.workers.metrics > docs/metrics.md`; do not edit -->",
        "",
        "The 36 hybrid metrics, computed in groups: asking for any metric "
        "computes its group once for the candidates that need it, and nothing is computed "
        "twice. Every metric is a float (booleans 0/1); a metric that was not computed, or "
        "is undefined for a grasp (no contact, no trial), is null, never 0. Symbols: `c` "
        "grasp centre, `φ` closing angle, `a` closing axis, `w_max` the gripper's maximum "
        "opening, `μ` its friction. The measured cost of each group per candidate (timed "
        "alone, without the groups it needs) is in `evaluator/group_costs.json` (`gmd bench "
        "metrics`).",
        "",
        "| group | kind | metrics | needs |",
        "|---|---|---|---|",
    ]
    for group in GROUPS:
        needs = ", ".join(group.requires) or "—"
        lines.append(f"| `{group.name}` | {group.kind} | {len(group.metrics)} | {needs} |")
    for group in GROUPS:
        method = group.method.format_map(parameters)
        lines += ["", f"## {group.name} ({group.kind})", "", method, ""]
        lines += ["| metric | unit | better | definition | reference |", "|---|---|---|---|---|"]
        for m in group.metrics:
            definition = m.definition.format_map(parameters)
            lines.append(f"| `{m.name}` | {m.unit} | {m.better} | {definition} | {m.reference} |")
    return "\n".join(lines) + "\n"
