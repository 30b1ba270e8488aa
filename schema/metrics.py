"""The metric registry: the 36 hybrid metrics, their groups, units, directions and definitions.

One place for the contract between the pipeline, the dataset columns, the evaluator and the
docs; ``docs/metrics.md`` is generated from it (``python -m gmd.schema.metrics``). The
computations live in ``gmd.workers.metrics``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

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
GMD = "GMD paper, Appendix A.2"

# Ordered as DESIGN.md lists them; the order is the column order of grasps.parquet.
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
                GMD,
            ),
            ("grasp_width", "m", NEITHER, "`|p2 − p1|`", GMD),
            ("width_margin", "m", HIGHER, "`w_max − grasp_width`", GMD),
            (
                "antipodal_angle",
                "rad",
                LOWER,
                "`max(∠(−n1, a), ∠(n2, a))`, the worst angle between an inward normal and the "
                "closing axis",
                GMD,
            ),
            (
                "force_closure",
                "0/1",
                HIGHER,
                "the line `d = (p2 − p1)/|p2 − p1|` lies inside both friction cones: "
                "`max(∠(−n1, d), ∠(n2, d)) ≤ atan μ`; 0 without contact",
                NGUYEN,
            ),
            (
                "min_friction",
                "1",
                LOWER,
                "least μ giving force closure: `tan max(∠(−n1, d), ∠(n2, d))`",
                GRASPNET,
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
        "Quasi-static gravity load with the object's centre of mass `g` (uniform density), "
        "mass `M` and radius ρ (largest vertex distance from `g`).",
        [
            ("com_offset", "m", LOWER, "distance of `g` from the closing line `c + t a`", GMD),
            ("center_distance", "1", LOWER, "`|(p1 + p2)/2 − g| / ρ`; null without contact", GMD),
            (
                "gravity_torque_ratio",
                "1",
                LOWER,
                "gravity torque about the closing line, `M·9.81·|(g − c)·b|` with `b` the "
                "horizontal unit vector across `a`, over the torsional friction two pads can "
                "resist, `2·μ·F·w_finger/3` (uniform pressure on a disc of the finger's width, "
                "F the force limit)",
                GMD,
            ),
        ],
        requires=("contacts",),
    ),
    _group(
        "pads",
        "priori",
        "A 5 × 5 grid of rays over each jaw's pad (finger width × the finger's length below "
        "and above the grasp plane) cast along the closing axis from the open jaw; the pad "
        "stops at its nearest hit, and rays whose hit lies within 2 mm of that stop are in "
        "contact.",
        [
            ("pad_occupancy", "1", HIGHER, "fraction of both pads' rays in contact", GMD),
            (
                "pad_normal_spread",
                "1",
                LOWER,
                "`1 − |mean unit normal|` over the rays in contact, averaged over the two pads "
                "(0 = flat patch); null when a pad touches nothing",
                GMD,
            ),
        ],
    ),
    _group(
        "collision",
        "priori",
        "The open jaws descend vertically onto the grasp pose; a 3 × 3 ray grid over each "
        "finger's footprint finds the highest surface below it (the table is z = 0).",
        [
            (
                "approach_clearance",
                "m",
                HIGHER,
                "`min` over both fingers of (finger tip height at the grasp pose − highest "
                "surface under the finger); negative = the jaw lands on the object or the "
                "table",
                GMD,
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
                GMD,
            ),
        ],
    ),
    _group(
        "robust_priori",
        "priori",
        "K = 10 perturbations of each grasp (x, y ~ N(0, 2.5 mm), φ ~ N(0, 5°)), the same K "
        "offsets for every candidate of an object, drawn from the job seed; contacts are "
        "recomputed for each.",
        [
            (
                "robust_force_closure",
                "1",
                HIGHER,
                "fraction of the perturbed grasps in force closure",
                DEXNET2,
            ),
        ],
    ),
    _group(
        "trial",
        "posteriori",
        "One PyBullet trial with the parametric gripper: the open gripper descends 0.04 m "
        "onto the grasp pose (24 steps), closes under velocity control limited to the force "
        "limit (72 steps), lifts 0.10 m (96 steps) and holds (48 steps), 1/240 s steps, "
        "from a saved world state; the object collides through its convex decomposition.",
        [
            (
                "sim_success",
                "0/1",
                HIGHER,
                "after the hold the object has risen ≥ 70 % of the lift, touches both fingers "
                "and not the table",
                JACQUARD,
            ),
            ("lift_ratio", "1", HIGHER, "object rise / hand rise over lift and hold", GMD),
            (
                "final_width",
                "m",
                NEITHER,
                "finger gap after closing (PyBullet's collision margin adds ~1 mm a side)",
                GMD,
            ),
            ("close_displacement", "m", LOWER, "object's xy displacement during closing", GMD),
            ("close_rotation", "rad", LOWER, "object's rotation during closing", GMD),
            (
                "lift_slip",
                "m",
                LOWER,
                "change of the object's position in the hand frame, closed → end of hold",
                GMD,
            ),
            (
                "lift_rotation",
                "rad",
                LOWER,
                "change of its orientation in the hand frame over the same time",
                GMD,
            ),
            (
                "contact_points",
                "count",
                HIGHER,
                "finger–object contact points at the end of the hold",
                GMD,
            ),
            (
                "normal_force_balance",
                "1",
                HIGHER,
                "`1 − |F_l − F_r|/(F_l + F_r)` of the fingers' normal forces; null without contact",
                GMD,
            ),
            (
                "friction_utilization",
                "1",
                LOWER,
                "tangential / (μ × normal) contact force; near 1 the grasp is about to slip; "
                "null without contact",
                GMD,
            ),
            (
                "table_contact_force",
                "N",
                LOWER,
                "largest hand–table normal force during descent and closing",
                GMD,
            ),
        ],
    ),
    _group(
        "shake",
        "posteriori",
        "The nominal trial, then, while held: a translational shake along x and y at rising "
        "amplitude (4 levels: 1, 2, 3, 4 cm at 2.5 Hz, one period per axis), then twists of "
        "±30° about the vertical and about the closing axis. Held = both fingers touch the "
        "object and it moved < 1 cm in the hand.",
        [
            ("shake_success", "0/1", HIGHER, "held after all four shake levels", EPPNER),
            (
                "shake_slip",
                "m",
                LOWER,
                "object's displacement in the hand over the shake; null if the trial dropped it",
                EPPNER,
            ),
            ("twist_success", "0/1", HIGHER, "held after both twists", GMD),
            (
                "max_shake_level",
                "level",
                HIGHER,
                "shake levels survived, 0–4 (0 when the trial dropped the object)",
                EPPNER,
            ),
        ],
    ),
    _group(
        "robust_trials",
        "posteriori",
        "N = 5 trials with noise, the same N draws for every candidate of an object: grasp "
        "pose (x, y ~ N(0, 2.5 mm), φ ~ N(0, 5°)), pad friction × U(0.7, 1.1) and mass × "
        "U(0.8, 1.25).",
        [
            ("robust_success_rate", "1", HIGHER, "fraction of noisy trials that succeed", DEXNET2),
            ("robust_slip_mean", "m", LOWER, "mean `lift_slip` over the noisy trials", GMD),
        ],
    ),
    _group(
        "contrastive",
        "contrastive",
        "Priori predictions against what the trials did.",
        [
            ("width_discrepancy", "m", LOWER, "`|grasp_width − final_width|`", GMD),
            (
                "center_shift",
                "m",
                LOWER,
                "distance, in the object's frame, between the grasp centre before the trial "
                "and the hand's centre after closing (how far the object was pushed)",
                GMD,
            ),
            (
                "closure_agreement",
                "1",
                LOWER,
                "`|robust_force_closure − robust_success_rate|`: 0 when analysis and "
                "simulation agree",
                GMD,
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


def metrics_markdown() -> str:
    """The metric reference page, generated so the docs cannot drift from the code."""
    lines = [
        "# Metrics",
        "",
        "<!-- generated by `python -m gmd.schema.metrics > docs/metrics.md`; do not edit -->",
        "",
        "The 36 hybrid metrics of DESIGN.md, computed in groups: asking for any metric "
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
        lines += ["", f"## {group.name} ({group.kind})", "", group.method, ""]
        lines += ["| metric | unit | better | definition | reference |", "|---|---|---|---|---|"]
        for m in group.metrics:
            lines.append(f"| `{m.name}` | {m.unit} | {m.better} | {m.definition} | {m.reference} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(metrics_markdown())
