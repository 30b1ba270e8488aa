"""The Ray head's health check: healthy while the head answers and has its workers.

``ray status`` alone answers on a head whose workers are gone (they exit when the head
restarts without GCS fault tolerance, and stay down without a restart policy), so a head
that can run nothing looks healthy. This check counts the nodes that ``ray status`` lists
under "Node status" and wants the head plus ``--min-workers`` of them:

    python -m gmd.services.ray_health --address 127.0.0.1:6379 --min-workers 1

Exit status 0 when healthy, 1 otherwise, with one line saying why (what Docker's and
Kubernetes' probes read).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys

# One line per node group in `ray status`: " 1 node_<hex id>" (a count, then the node).
_NODE_LINE = re.compile(r"^\s*(\d+)\s+node_[0-9a-f]+\s*$")
STATUS_SECONDS = 8.0


def nodes_up(status: str) -> int:
    """The nodes that ``ray status`` lists as up (active or idle; not pending, not failed)."""
    count, in_nodes = 0, False
    for line in status.splitlines():
        heading = line.strip().rstrip(":")
        if heading in {"Active", "Idle"}:
            in_nodes = True
        elif heading in {"Pending", "Recent failures", "Resources"}:
            in_nodes = False
        elif in_nodes and (match := _NODE_LINE.match(line)):
            count += int(match.group(1))
    return count


def check(address: str, min_workers: int, timeout: float = STATUS_SECONDS) -> str | None:
    """Why the cluster at ``address`` is unhealthy, or None when it has its workers."""
    try:
        status = subprocess.run(
            ["ray", "status", f"--address={address}"],
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return f"ray status did not answer in {timeout:g} s"
    if status.returncode != 0:
        last = (status.stderr.strip().splitlines() or ["no output"])[-1]
        return f"ray status failed: {last[:200]}"
    workers = nodes_up(status.stdout) - 1  # the head is one of the nodes
    if workers < min_workers:
        return f"{max(workers, 0)} worker nodes joined, {min_workers} wanted"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gmd.services.ray_health")
    parser.add_argument("--address", default="127.0.0.1:6379", help="the head's GCS address")
    parser.add_argument("--min-workers", type=int, default=1, help="worker nodes wanted")
    args = parser.parse_args(argv)
    problem = check(args.address, args.min_workers)
    print(problem or "healthy", file=sys.stderr if problem else sys.stdout)
    return 1 if problem else 0


if __name__ == "__main__":
    sys.exit(main())
