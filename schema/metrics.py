"""The names of the 36 hybrid metrics and the groups that compute them.

This is the contract between the pipeline, the dataset columns and the evaluator; the
definitions, units and formulas live with the computations in ``gmd.workers``.
"""

from __future__ import annotations

# Ordered as DESIGN.md lists them; the order is the column order of grasps.parquet.
METRIC_GROUPS: dict[str, tuple[str, ...]] = {
    "contacts": (
        "contact_found",
        "grasp_width",
        "width_margin",
        "antipodal_angle",
        "force_closure",
        "min_friction",
    ),
    "wrench": ("epsilon_quality", "wrench_volume"),
    "mass": ("com_offset", "center_distance", "gravity_torque_ratio"),
    "pads": ("pad_occupancy", "pad_normal_spread"),
    "collision": ("approach_clearance",),
    "shape": ("axis_alignment",),
    "robust_priori": ("robust_force_closure",),
    "trial": (
        "sim_success",
        "lift_ratio",
        "final_width",
        "close_displacement",
        "close_rotation",
        "lift_slip",
        "lift_rotation",
        "contact_points",
        "normal_force_balance",
        "friction_utilization",
        "table_contact_force",
    ),
    "shake": ("shake_success", "shake_slip", "twist_success", "max_shake_level"),
    "robust_trials": ("robust_success_rate", "robust_slip_mean"),
    "contrastive": ("width_discrepancy", "center_shift", "closure_agreement"),
}

PRIORI_GROUPS = ("contacts", "wrench", "mass", "pads", "collision", "shape", "robust_priori")
POSTERIORI_GROUPS = ("trial", "shake", "robust_trials")
CONTRASTIVE_GROUPS = ("contrastive",)

METRIC_NAMES: tuple[str, ...] = tuple(name for group in METRIC_GROUPS.values() for name in group)

METRIC_TO_GROUP: dict[str, str] = {
    name: group for group, names in METRIC_GROUPS.items() for name in names
}

assert len(METRIC_NAMES) == 36 and len(set(METRIC_NAMES)) == 36
