"""The ``wrench`` priori group: Ferrari-Canny epsilon and the volume of the grasp wrench space.

Each soft-finger contact contributes a prism of primitive wrenches (friction-pyramid edges
times ± torsion), a fixed local polytope mapped linearly into wrench space. A linear map
keeps the face lattice, so every facet of the grasp wrench space (GWS) is spanned by a face
of one contact's prism and a face of the other's, from a list known in advance: epsilon and
volume are computed for the whole batch at once with small fixed-size linear algebra, where
the textbook way calls qhull once per grasp (``epsilon_by_hull`` below, kept as the check).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class WrenchParams:
    cone_edges: int = 8  # sides of the friction pyramid per contact
    torsion_radius: float = 0.005  # m; torsional friction limit is mu * radius * f_n


def contact_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents orthogonal to each normal, chosen the same way every time.

    Parameters
    ----------
    normals : (..., 3) float64, unit inward contact normals

    Returns
    -------
    t1, t2 : (..., 3) float64
    """
    helper = np.where(
        np.abs(normals[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    )
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(normals, t1)


def local_prism(cone_edges: int, friction: float, torsion: float) -> np.ndarray:
    """(2m, 4) float64, primitive wrenches in contact coordinates (f_n, f_t1, f_t2, tau).

    The pyramid circumscribes the friction cone (radius ``friction / cos(pi / m)``), so a
    grasp in force closure for the true cone keeps the origin inside the discretised GWS.
    Vertex ``j`` is the bottom (``-torsion``) layer, ``m + j`` the top layer.
    """
    m = cone_edges
    angles = 2 * np.pi * np.arange(m) / m
    radius = friction / np.cos(np.pi / m)
    ring = np.column_stack([np.ones(m), radius * np.cos(angles), radius * np.sin(angles)])
    bottom = np.column_stack([ring, np.full(m, -torsion)])
    top = np.column_stack([ring, np.full(m, torsion)])
    return np.vstack([bottom, top])


def primitive_wrenches(
    points: np.ndarray,
    normals: np.ndarray,
    center_of_mass: np.ndarray,
    radius: float,
    friction: float,
    params: WrenchParams = WrenchParams(),
) -> tuple[np.ndarray, np.ndarray]:
    """Linear maps of the two contacts and their primitive wrenches.

    Parameters
    ----------
    points : (n, 2, 3) float64, metres, contacts
    normals : (n, 2, 3) float64, unit inward normals (the direction the jaw pushes)
    center_of_mass : (3,) float64, metres, the torque reference
    radius : float, metres, torque scale (torques are divided by it)

    Returns
    -------
    maps : (n, 2, 6, 4) float64, contact coordinates -> wrench
    wrenches : (n, 4m, 6) float64, contact 0's prism vertices, then contact 1's
    """
    t1, t2 = contact_frames(normals)
    lever = points - center_of_mass
    columns = []
    for direction in (normals, t1, t2):
        columns.append(np.concatenate([direction, np.cross(lever, direction) / radius], -1))
    columns.append(np.concatenate([np.zeros_like(normals), normals / radius], -1))
    maps = np.stack(columns, axis=-1)
    prism = local_prism(params.cone_edges, friction, friction * params.torsion_radius)
    wrenches = np.einsum("ncij,kj->ncki", maps, prism)
    return maps, wrenches.reshape(len(points), -1, 6)


# -- the face lattice ----------------------------------------------------------------------


@dataclass(frozen=True)
class _Lattice:
    """Facet candidates of the GWS as index tables into the 4m stacked prism vertices."""

    spanning: np.ndarray  # (K, 6) vertices that fix each candidate's hyperplane
    members: np.ndarray  # (K,) how many vertices the two faces hold together
    kind: np.ndarray  # (K,) 0: prism0 + edge1, 1: edge0 + prism1, 2: face0 + face1
    first: np.ndarray  # (K,) index of contact 0's face in its table (prism/edge/face)
    second: np.ndarray  # (K,) same for contact 1
    edges: np.ndarray  # (3m, 2) local vertex pairs
    faces: list  # m + 2 faces, each a cyclic list of local vertices
    face_spanning: np.ndarray  # (m + 2, 3)


@lru_cache(maxsize=8)
def _lattice(m: int) -> _Lattice:
    bottom, top = list(range(m)), [m + j for j in range(m)]
    edges = [(j, (j + 1) % m) for j in range(m)]
    edges += [(m + j, m + (j + 1) % m) for j in range(m)]
    edges += [(j, m + j) for j in range(m)]
    faces = [bottom, top[::-1]]
    faces += [[j, (j + 1) % m, m + (j + 1) % m, m + j] for j in range(m)]
    face_spanning = np.array([f[:3] for f in faces])
    prism_spanning = [0, 1, 2, m]
    offset = 2 * m  # contact 1's vertices follow contact 0's
    spanning, members, kind, first, second = [], [], [], [], []
    for e, edge in enumerate(edges):
        spanning.append(prism_spanning + [offset + v for v in edge])
        members.append(2 * m + 2)
        kind.append(0), first.append(0), second.append(e)
    for e, edge in enumerate(edges):
        spanning.append(list(edge) + [offset + v for v in prism_spanning])
        members.append(2 * m + 2)
        kind.append(1), first.append(e), second.append(0)
    for a, b in itertools.product(range(len(faces)), repeat=2):
        spanning.append(list(face_spanning[a]) + [offset + v for v in face_spanning[b]])
        members.append(len(faces[a]) + len(faces[b]))
        kind.append(2), first.append(a), second.append(b)
    return _Lattice(
        np.array(spanning),
        np.array(members),
        np.array(kind),
        np.array(first),
        np.array(second),
        np.array(edges),
        faces,
        face_spanning,
    )


# -- exterior algebra for the volume ---------------------------------------------------------


def _subsets(n: int, k: int) -> list[tuple[int, ...]]:
    return list(itertools.combinations(range(n), k))


@lru_cache(maxsize=4)
def _pairing(k: int) -> np.ndarray:
    """(C(6,k), C(6,6-k)) signs with alpha ^ beta = alpha @ P @ beta in six dimensions."""
    low, high = _subsets(6, k), _subsets(6, 6 - k)
    index = {s: i for i, s in enumerate(high)}
    pairing = np.zeros((len(low), len(high)))
    for i, subset in enumerate(low):
        rest = tuple(sorted(set(range(6)) - set(subset)))
        order = list(subset) + list(rest)
        inversions = sum(a > b for a, b in itertools.combinations(order, 2))
        pairing[i, index[rest]] = -1.0 if inversions % 2 else 1.0
    return pairing


def _compound(maps: np.ndarray, k: int) -> np.ndarray:
    """(..., C(6,k), C(4,k)) k-th compound matrix (all k x k minors) of (..., 6, 4) maps."""
    rows, cols = _subsets(6, k), _subsets(4, k)
    r = np.array(rows)[:, None, :, None]
    c = np.array(cols)[None, :, None, :]
    minors = maps[..., r, c]  # (..., R, C, k, k)
    return np.linalg.det(minors)


@lru_cache(maxsize=8)
def _local_multivectors(m: int, friction: float, torsion: float):
    """k-vectors, in contact coordinates, of the cones from the origin over each face."""
    prism, lattice = local_prism(m, friction, torsion), _lattice(m)
    edge_vectors = []
    for a, b in lattice.edges:
        pair = prism[[a, b]]
        edge_vectors.append([np.linalg.det(pair[:, list(c)]) for c in _subsets(4, 2)])
    face_vectors = []
    for face in lattice.faces:
        total = np.zeros(4)
        for j in range(1, len(face) - 1):
            triangle = prism[[face[0], face[j], face[j + 1]]]
            total += [np.linalg.det(triangle[:, list(c)]) for c in _subsets(4, 3)]
        face_vectors.append(total)
    # The cone over the whole prism is four-dimensional: its 4-vector is its volume form.
    fan = [(0, j, j + 1) for j in range(1, m - 1)]
    volume = 0.0
    for a, b, c in fan:
        a2, b2, c2 = a + m, b + m, c + m
        for tet in ((a, b, c, a2), (b, c, a2, b2), (c, a2, b2, c2)):
            volume += abs(np.linalg.det(prism[list(tet)]))
    return np.array(edge_vectors), np.array(face_vectors), volume


# -- the metrics -----------------------------------------------------------------------------


_CHUNK = 512


def wrench_metrics(
    points: np.ndarray,
    normals: np.ndarray,
    in_closure: np.ndarray,
    center_of_mass: np.ndarray,
    radius: float,
    friction: float,
    params: WrenchParams = WrenchParams(),
) -> dict[str, np.ndarray]:
    """``epsilon_quality`` and ``wrench_volume`` for a batch of two-contact grasps.

    Parameters
    ----------
    points, normals : (n, 2, 3) float64, contacts and unit inward normals
    in_closure : (n,) bool, force closure against the true friction cones; both metrics
        are 0 elsewhere (the GWS then does not enclose the origin)

    Returns
    -------
    metrics : dict of (n,) float64
    """
    n = len(points)
    epsilon, volume = np.zeros(n), np.zeros(n)
    rows = np.flatnonzero(in_closure)
    if len(rows) == 0:
        return {"epsilon_quality": epsilon, "wrench_volume": volume}
    lattice = _lattice(params.cone_edges)
    maps, wrenches = primitive_wrenches(
        points[rows], normals[rows], center_of_mass, radius, friction, params
    )
    # Chunks keep the (chunk, K, 6, 6) systems in cache; larger batches run slower.
    parts = [
        _facets(maps[i : i + _CHUNK], wrenches[i : i + _CHUNK], lattice, friction, params)
        for i in range(0, len(rows), _CHUNK)
    ]
    eps, vol, exact = (np.concatenate(column) for column in zip(*parts, strict=True))
    # A facet holding more vertices than its two faces (a symmetric contact pair) is not the
    # join the volume formula assumes; qhull measures those grasps' volume instead.
    for i in np.flatnonzero(~exact):
        vol[i] = _hull_volume(wrenches[i])
    epsilon[rows], volume[rows] = eps, vol
    return {"epsilon_quality": epsilon, "wrench_volume": volume}


def _facets(maps, wrenches, lattice: _Lattice, friction: float, params: WrenchParams):
    """Epsilon, volume and whether the volume is exact, for grasps whose GWS holds 0."""
    system = wrenches[:, lattice.spanning]  # (b, K, 6, 6)
    ones = np.ones((*system.shape[:-1], 1))
    try:
        normal = np.linalg.solve(system, ones)[..., 0]  # (b, K, 6): facet planes n.w = 1
    except np.linalg.LinAlgError:  # an exactly singular candidate: set those aside first
        singular = np.abs(np.linalg.det(system)) < 1e-300
        system[singular] = np.eye(6)
        normal = np.linalg.solve(system, ones)[..., 0]
        normal[singular] = np.inf
    # A candidate whose points do not fix a plane gives an arbitrary one. That is harmless:
    # any plane with every primitive on its inner side lies at least epsilon from the
    # origin, so it cannot lower the minimum, and its cone volume below is exactly zero.
    with np.errstate(invalid="ignore", over="ignore"):
        support = normal @ wrenches.transpose(0, 2, 1)
        valid = np.all(support <= 1.0 + 1e-9, axis=-1)
    distance = np.where(valid, 1.0 / np.linalg.norm(normal, axis=-1), np.inf)
    epsilon = distance.min(axis=1)
    epsilon[~np.isfinite(epsilon)] = 0.0

    # Volume: the cone from the origin over a facet conv(F0 u F1) is the join of the cones
    # over F0 and F1, so its 6-volume is |Omega(F0) ^ Omega(F1)| / 6! with Omega the k-vector
    # of each face's cone, a compound matrix of the contact's map times a constant.
    edge_local, face_local, prism_local = _local_multivectors(
        params.cone_edges, friction, friction * params.torsion_radius
    )
    edges = np.einsum("bcij,ej->bcei", _compound(maps, 2), edge_local)  # (b, 2, 3m, 15)
    faces = np.einsum("bcij,fj->bcfi", _compound(maps, 3), face_local)  # (b, 2, m+2, 20)
    prisms = _compound(maps, 4)[..., 0] * prism_local  # (b, 2, 15)
    cone = np.zeros(valid.shape)
    k0, k1, k2 = (lattice.kind == kind for kind in range(3))
    p4, p3 = _pairing(4), _pairing(3)
    cone[:, k0] = np.einsum("bi,ij,bkj->bk", prisms[:, 0], p4, edges[:, 1][:, lattice.second[k0]])
    cone[:, k1] = np.einsum("bi,ij,bkj->bk", prisms[:, 1], p4, edges[:, 0][:, lattice.first[k1]])
    cone[:, k2] = np.einsum(
        "bki,ij,bkj->bk",
        faces[:, 0][:, lattice.first[k2]],
        p3,
        faces[:, 1][:, lattice.second[k2]],
    )
    volume = np.where(valid, np.abs(cone), 0.0).sum(axis=1) / 720.0
    on_plane = np.abs(support - 1.0) <= 1e-7 * np.maximum(1.0, np.abs(support))
    exact = ~np.any(valid & (on_plane.sum(axis=-1) > lattice.members), axis=1)
    # The same facet may be reached through different spanning vertices only when it is
    # degenerate, which ``exact`` already excludes.
    return epsilon, volume, exact


def _hull_volume(points: np.ndarray) -> float:
    """The volume of the points' hull. Where qhull's exact merging fails on nearly
    degenerate input (seen: "wide merge" topology errors on symmetric contact pairs, 2
    grasps in a 1,000-scene job), the input is joggled ('QJ', perturbations around 1e-11
    of its width), which always gives a hull; the volume moves by as little."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points).volume)
    except QhullError:
        return float(ConvexHull(points, qhull_options="QJ").volume)


def epsilon_by_hull(wrenches: np.ndarray) -> tuple[float, float]:
    """Epsilon and volume of one grasp with one qhull call: the reference the batch must match.

    Parameters
    ----------
    wrenches : (k, 6) float64, primitive wrenches

    Returns
    -------
    epsilon, volume : float (epsilon 0 when the origin is not strictly inside)
    """
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(wrenches)
    except QhullError:
        return 0.0, 0.0
    offsets = -hull.equations[:, -1]  # distance of the origin from each facet plane
    return (float(offsets.min()) if np.all(offsets > 0) else 0.0), float(hull.volume)
