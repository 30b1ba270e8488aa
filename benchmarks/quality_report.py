"""The quality experiment's goals, its plain-text tables and its plot."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gmd.benchmarks.quality_domains import DOMAINS, FLOORS
from gmd.benchmarks.quality_policies import POLICIES

PAPER_JACCARD = 0.742  # GR-ConvNet trained and tested on the paper's own data


def quality_goals(simulated: dict[str, Any], jaccard: dict[str, Any]) -> dict[str, bool | None]:
    """Issue 18's goals, fixed before the first full run: in the judge's domain hybrid
    above ε-only and above sim-success-only (more wins than losses, sign test p < 0.05),
    every trained policy at least 10 points above the centroid floor; the hybrid network's
    Jaccard against its own labels at least the paper's 74.2 %. A goal about a policy no
    network was trained on is None (not tested)."""
    judge = simulated["judge"]

    def beats(other: str) -> bool | None:
        pair = judge["paired"].get(f"hybrid vs {other}")
        if pair is None:
            return None
        return pair["wins"] > pair["losses"] and pair["sign_test_p"] < 0.05

    floor = judge["rates"]["centroid"]["rate"]
    models = [n for n in judge["rates"] if n not in FLOORS]
    return {
        "hybrid_above_epsilon": beats("epsilon"),
        "hybrid_above_sim_success": beats("sim_success"),
        "trained_10_points_above_centroid": all(
            judge["rates"][p]["rate"] >= floor + 0.10 for p in models
        ),
        "hybrid_jaccard_at_least_paper": (
            jaccard["hybrid"]["hybrid"] >= PAPER_JACCARD if "hybrid" in jaccard else None
        ),
    }


def _percent(share: dict[str, Any]) -> str:
    if share["estimate"] is None:
        return f"{'-':>22}"
    low, high = share["interval_95"]
    return f"{100 * share['estimate']:5.1f}% ({100 * low:4.1f}-{100 * high:5.1f}%)"


def format_table(report: dict[str, Any]) -> str:
    """The report as the plain-text tables ``gmd bench quality`` prints."""
    runs, job = report["runs"], report["job"]
    level = report["label_level"]
    simulated = report["simulated"]
    names = list(simulated["judge"]["rates"])
    costs, overlap = report["jobs"], report["hybrid_against_job"]
    lines = [
        f"{job['train_objects']} training and {job['test_objects']} unseen test objects "
        f"({len(job['failed'])} failed), {len(runs)} run(s); {report['test_images']} test "
        f"images in all; robust epsilon threshold {report['epsilon_threshold']['threshold']:.4g}",
        "",
        f"hybrid (full protocol): {costs['full']['filled_in']} grasps filled in; hybrid_job "
        f"(the factory's default, fill-in budget {report['params']['fill_in_budget']}): "
        f"{costs['factory']['filled_in']} filled in, {costs['factory']['unlabelled']} "
        f"unlabelled, {costs['factory']['trials']} trials, "
        f"{costs['factory']['cpu_seconds']:.0f} CPU-s; positives: {overlap['both']} in both, "
        f"{overlap['full_only']} full protocol only, {overlap['job_only']} hybrid_job only",
        "",
        f"labels against the judge ({len(level['sampled'])} grasps judged, "
        f"{level['attempts']} attempts; judge positives "
        f"{_percent(level['judge_positive_share'])} of all grasps)",
        f"{'policy':<12} {'judge accepts its positives':>28} {'rejects its negatives':>24} "
        f"{'agreement':>24}",
    ]
    for name in POLICIES:
        shares = level["policies"][name]
        lines.append(
            f"{name:<12} {_percent(shares['judge_accepts_positives']):>28} "
            f"{_percent(shares['judge_rejects_negatives']):>24} "
            f"{_percent(shares['agreement']):>24}"
        )
    lines += [
        "",
        f"{'group':<14} {'objects':>7} {'grasps':>8}  positive share: "
        + "  ".join(f"{p:>11}" for p in (*POLICIES, "judge")),
    ]
    for group, row in report["difficulty"].items():
        shares = [row[f"{p}_positive_share"] for p in POLICIES] + [row["judge_positive_share"]]
        lines.append(
            f"{group:<14} {row['objects']:>7} {row['grasps']:>8}                  "
            + "  ".join(f"{100 * v:10.1f}%" for v in shares)
        )
    lines += [
        "",
        f"{'trained on':<13} {'pos. share':>10}  "
        + "  ".join(f"{'J vs ' + p:>16}" for p in POLICIES)
        + "  "
        + "  ".join(f"{d + ' success (95 %)':>30}" for d in DOMAINS),
    ]
    for name in names:
        if name not in FLOORS:
            share = f"{100 * report['training'][name]['positive_share']:9.1f}%"
            jaccard = "  ".join(f"{100 * report['jaccard'][name][p]:15.1f}%" for p in POLICIES)
        else:
            share, jaccard = f"{'-':>10}", "  ".join(f"{'-':>16}" for _ in POLICIES)
        cells = []
        for domain in DOMAINS:
            sim = simulated[domain]["rates"][name]
            low, high = sim["interval_95"]
            cells.append(
                f"{sim['successes']:>4}/{sim['attempts']:<4} {100 * sim['rate']:5.1f}% "
                f"({100 * low:4.1f}-{100 * high:5.1f}%)"
            )
        lines.append(f"{name:<13} {share}  {jaccard}  " + "  ".join(f"{c:>30}" for c in cells))
    lines.append("")
    for run in runs:
        for domain in DOMAINS:
            rates = ", ".join(
                f"{name} {run['simulated'][domain]['rates'][name]['successes']}" for name in names
            )
            lines.append(
                f"seed {run['seed']} {domain}: successes of "
                f"{run['simulated'][domain]['rates'][names[0]]['attempts']}: {rates}"
            )
    lines.append("")
    for domain in DOMAINS:
        for pair, paired in simulated[domain]["paired"].items():
            lines.append(
                f"{domain}: {pair}: wins {paired['wins']}, losses {paired['losses']} "
                f"(sign test p = {paired['sign_test_p']:.3g})"
            )
    lines.append("")
    for goal, met in report["goals"].items():
        verdict = {
            True: "met",
            False: "not met",
            None: "not tested (no network trained on a policy it needs)",
        }[met]
        lines.append(f"goal {goal}: {verdict}")
    lines.append(
        f"paper: GR-ConvNet on its own data, Jaccard {100 * PAPER_JACCARD:.1f}%; "
        f"{report['seconds']['total']:.0f} s in all"
    )
    return "\n".join(lines)


def plot_quality(report: dict[str, Any], path: str | Path) -> None:
    """Two panels: success in each domain with 95 % intervals, and the Jaccard matrix."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    simulated = report["simulated"]
    names = list(simulated["judge"]["rates"])
    models = [n for n in names if n not in FLOORS]
    figure, (left, right) = plt.subplots(1, 2, figsize=(12, 4.4))
    x = np.arange(len(names))
    width = 0.38
    for k, domain in enumerate(DOMAINS):
        rates = np.array([100 * simulated[domain]["rates"][n]["rate"] for n in names])
        # Clipped at 0: the interval's ends can round a hair past the rate at 0 % and 100 %.
        bounds = np.array([simulated[domain]["rates"][n]["interval_95"] for n in names]) * 100
        errors = np.clip(np.array([rates - bounds[:, 0], bounds[:, 1] - rates]), 0, None)
        left.bar(
            x + (k - 0.5) * width,
            rates,
            width,
            yerr=errors,
            capsize=3,
            label={"judge": "MuJoCo judge, noisy", "pybullet": "PyBullet, nominal"}[domain],
        )
    left.set_xticks(x, [n.replace("_", "\n") for n in names])
    left.set_ylabel("grasp success on unseen objects (%)")
    left.set_ylim(0, 110)
    left.legend(fontsize=8, loc="upper right")
    left.set_title(
        f"top grasp, {simulated['judge']['rates'][names[0]]['attempts']} attempts per model "
        f"and domain, {len(report['runs'])} run(s)"
    )
    width = 0.8 / len(POLICIES)
    x = np.arange(len(models))
    for k, labels in enumerate(POLICIES):
        values = [100 * report["jaccard"][model][labels] for model in models]
        offset = (k - (len(POLICIES) - 1) / 2) * width
        right.bar(x + offset, values, width, label=f"against {labels} labels")
    right.axhline(100 * PAPER_JACCARD, color="k", lw=0.8, ls="--", label="paper, GR-ConvNet")
    right.set_xticks(x, [f"trained on\n{p}" for p in models])
    right.set_ylabel("Jaccard accuracy on unseen objects (%)")
    # Headroom above 100 % keeps the legend off the bars.
    right.set_ylim(0, 125)
    right.set_yticks(range(0, 101, 20))
    right.legend(fontsize=8, loc="upper center", ncol=2)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
