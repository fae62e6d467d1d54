"""Names for the learned body tree: generated, or a skeleton template's when the topology matches.

Without a template the root segment is ``root`` and the others ``j1``, ``j2`` ... in tree order
(parents first).  With a template (``default-human`` or a skeleton YAML) the template's joints
that have DOFs are its segments; the learned tree must be isomorphic to that tree (as an
unrooted tree, re-rooted at the template's root).  Among the isomorphisms (left and right limbs,
or any other subtrees of equal shape, can be swapped) the one whose joint positions and segment
centroids, at the take's reference frame, best fit the template's rest pose by a similarity
transform (rotation, not reflection: the feet point forward) wins.  A template never forces a
topology: when no isomorphism exists, the take is refused with the joints that are missing (found
by merging up to two template segments into their parents, which is what a joint that never
moves does to the rigid groups) or with the segment counts.  Template joints without DOFs (hands,
toes) are added as bone ends, their offsets turned and scaled like the fit.

Not here: learning the tree (topology.py).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from cagecap.track.fitting.topology import ModelRefused, Topology
from cagecap.track.skeleton import Joint, Skeleton

MAX_MISSING = 2  # template joints searched for when the learned tree has fewer segments


@dataclass
class Naming:
    """``order`` body groups in skeleton order (parents first), ``parent[g]`` (may differ from the
    learned tree's: re-rooted), ``names`` per ``order``, ``ends`` bone-end joints (name, parent, offset)."""

    order: list[int]
    parent: dict[int, int]
    names: list[str]
    template: str | None = None
    skeleton_name: str = "learned"
    ends: list[tuple[str, str, tuple[float, float, float]]] = field(default_factory=list)

    def end_joints(self) -> list[Joint]:
        return [Joint(n, p, off) for n, p, off in self.ends]


def generated_names(topo: Topology) -> Naming:
    parent = {g: int(topo.parent[g]) for g in topo.order}
    return Naming(list(topo.order), parent, ["root"] + [f"j{k}" for k in range(1, len(topo.order))])


def _adjacency(topo: Topology) -> dict[int, list[int]]:
    adj: dict[int, list[int]] = {g: [] for g in topo.order}
    for g in topo.order:
        p = int(topo.parent[g])
        if p >= 0:
            adj[g].append(p)
            adj[p].append(g)
    return adj


def _canon(adj: dict[int, list[int]], node: int, parent: int | None, memo: dict) -> str:
    key = (node, parent)
    if key not in memo:
        memo[key] = "(" + "".join(sorted(_canon(adj, c, node, memo) for c in adj[node] if c != parent)) + ")"
    return memo[key]


def _maps(al: dict, l_node: int, l_par: int | None, at: dict, t_node: int, t_par: int | None,
          cl: dict, ct: dict) -> Iterator[dict[int, int]]:
    """Every isomorphism of the rooted subtrees (l_node under l_par) -> (t_node under t_par)."""
    lk = [c for c in al[l_node] if c != l_par]
    tk = [c for c in at[t_node] if c != t_par]
    classes: dict[str, tuple[list[int], list[int]]] = {}
    for c in lk:
        classes.setdefault(_canon(al, c, l_node, cl), ([], []))[0].append(c)
    for c in tk:
        classes.setdefault(_canon(at, c, t_node, ct), ([], []))[1].append(c)
    options = []
    for ls, ts in classes.values():
        if len(ls) != len(ts):
            return
        options.append([list(zip(ls, perm)) for perm in itertools.permutations(ts)])
    for combo in itertools.product(*options):
        pairs = [p for group in combo for p in group]
        sub: list[list[dict[int, int]]] = [list(_maps(al, a, l_node, at, b, t_node, cl, ct)) for a, b in pairs]
        for choice in itertools.product(*sub):
            m = {l_node: t_node}
            for d in choice:
                m.update(d)
            yield m


def _similarity(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (N, 3) A -> (K, N, 3) B (K frames, NaN = unseen): per frame the RMS residual of the best
    rotation + scale + translation (inf with fewer than 3 points seen), R (K, 3, 3) and scale (K,)."""
    w = np.all(np.isfinite(B), axis=2).astype(np.float64)            # (K, N)
    n = w.sum(axis=1)
    Bz = np.where(w[..., None] > 0, B, 0.0)
    wn = w / np.maximum(n, 1.0)[:, None]
    ma = wn @ A                                                       # (K, 3)
    mb = np.einsum("kn,kni->ki", wn, Bz)
    A0 = A[None] - ma[:, None]
    B0 = Bz - mb[:, None]
    H = np.einsum("kn,kni,knj->kij", w, A0, B0)
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("kji,klj->kil", Vt, U)))       # det(V U^T)
    D = np.ones((len(B), 3))
    D[:, 2] = d
    R = np.einsum("kji,kj,klj->kil", Vt, D, U)                        # V diag(d) U^T
    s = np.sum(S * D, axis=1) / np.maximum(np.einsum("kn,kni,kni->k", w, A0, A0), 1e-12)
    res = B0 - s[:, None, None] * np.einsum("kij,knj->kni", R, A0)
    rms = np.sqrt(np.einsum("kn,kni,kni->k", w, res, res) / np.maximum(n, 1.0))
    return np.where(n >= 3, rms, np.inf), R, s


@dataclass(frozen=True)
class _Tree:
    """A template's segment tree: DOF joints (template indices), adjacency, points per segment."""

    nodes: list[int]
    adj: dict[int, list[int]]
    up: dict[int, int]                  # DOF parent (-1: the root)
    joint_pos: dict[int, np.ndarray]    # template rest joint positions
    middle: dict[int, np.ndarray]       # mean of the joint and its child joints


def _template_tree(t: Skeleton, merged: tuple[int, ...] = ()) -> _Tree:
    pos = t.positions(t.zero_params())
    dof = [j for j in range(t.n_joints) if t.joints[j].dofs and j not in merged]

    def up(j: int) -> int:
        p = int(t.parents[j])
        while p >= 0 and p not in dof:
            p = int(t.parents[p])
        return p

    adj: dict[int, list[int]] = {j: [] for j in dof}
    for j in dof:
        p = up(j)
        if p >= 0:
            adj[j].append(p)
            adj[p].append(j)
    middle = {}
    for j in dof:
        kids = [c for c in range(t.n_joints) if up(c) == j or (int(t.parents[c]) == j)]
        middle[j] = np.mean([pos[j]] + [pos[c] for c in kids], axis=0)
    return _Tree(dof, adj, {j: up(j) for j in dof}, {j: pos[j] for j in dof}, middle)


@dataclass(frozen=True)
class Geometry:
    """The learned body on K frames of the take, the reference frame first: ``edge[(a, b)]`` (a < b)
    (K, 3) joint positions, ``origin[g]`` (K, 3) each group frame's origin, ``centroid[g]`` (K, 3)
    its markers' centroid (mm, NaN where unseen)."""

    edge: dict[tuple[int, int], np.ndarray]
    origin: dict[int, np.ndarray]
    centroid: dict[int, np.ndarray]

    def joint(self, g: int, parent: int) -> np.ndarray:
        return self.origin[g] if parent < 0 else self.edge[(min(g, parent), max(g, parent))]


def _score(tree: _Tree, m: dict[int, int], geo: Geometry) -> tuple[tuple[bool, float], np.ndarray, float]:
    """An assignment (learned group -> template joint) -> the median over the geometry's frames of the
    similarity residual to the template's rest pose, and the reference frame's rotation and scale.

    One frame's pose can be far from the rest pose (an arm raised, the trunk bent) and the trunk's
    joints are nearly symmetric front to back: on one frame the left/right swapped assignment turned
    half a turn about the vertical can fit better (random:6101 sparse named every left segment
    right): the residual is dominated by the pose, the same for both.  What tells them apart is what
    is not symmetric front to back (the template's feet reach forward from the ankles): an assignment
    whose fitted turn puts those points behind is mirrored, and ranks after every one that is not;
    among those, the median residual over the frames (most are near a neutral stance) decides."""
    inv = {j: g for g, j in m.items()}
    A, B = [], []
    for g, j in m.items():
        A += [tree.joint_pos[j], tree.middle[j]]
        B += [geo.joint(g, inv[tree.up[j]] if tree.up[j] >= 0 else -1), geo.centroid[g]]
    At, Bl = np.array(A), np.stack(B, axis=1)
    rms, R, k = _similarity(At, Bl)
    ok = np.isfinite(rms)
    if not ok.any():
        return (True, float("inf")), R[0], float(k[0])
    # front-back agreement: each segment's reach from its joint (template: middle - joint; learned:
    # markers' centroid - joint) along the template's forward axis x, the learned one turned into it
    reach_t = (At[1::2] - At[0::2])[:, 0]
    reach_l = np.einsum("kij,kni->knj", R, Bl[:, 1::2] - Bl[:, 0::2])[..., 0]
    fwd = np.nansum(reach_t[None] * reach_l, axis=1)
    return (bool(np.median(fwd[ok]) < 0.0), float(np.median(rms[ok]))), R[0], float(k[0])


def _best(topo: Topology, tree: _Tree, root_t: int, geo: Geometry
          ) -> tuple[tuple[bool, float], dict[int, int] | None, np.ndarray, float]:
    al = _adjacency(topo)
    cl: dict = {}
    ct: dict = {}
    target = _canon(tree.adj, root_t, None, ct)
    best: tuple[tuple[bool, float], dict[int, int] | None, np.ndarray, float] = ((True, float("inf")), None,
                                                                                np.eye(3), 1.0)
    if len(al) != len(tree.nodes):
        return best
    for r in al:
        if _canon(al, r, None, cl) != target:
            continue
        for m in itertools.islice(_maps(al, r, None, tree.adj, root_t, None, cl, ct), 512):
            s, R, k = _score(tree, m, geo)
            if s < best[0]:
                best = (s, m, R, k)
    return best


def match_template(topo: Topology, template: Skeleton, geo: Geometry) -> Naming:
    """Name the learned tree after ``template`` -> :class:`Naming`; raises ModelRefused naming
    what is missing when the topology does not match."""
    tree = _template_tree(template)
    score, m, R, scale = _best(topo, tree, 0, geo)
    if m is None:
        raise ModelRefused(_mismatch(topo, template, tree, geo))
    inv = {j: g for g, j in m.items()}
    order = [inv[j] for j in range(template.n_joints) if j in inv]
    parent = {}
    for g in order:
        j = m[g]
        p = int(template.parents[j])
        while p >= 0 and p not in inv:
            p = int(template.parents[p])
        parent[g] = inv[p] if p >= 0 else -1
    names = [template.joint_names[m[g]] for g in order]
    ends = []
    for j in range(template.n_joints):
        if template.joints[j].dofs or int(template.parents[j]) not in inv:
            continue
        off = scale * (R @ template.offsets[j])
        ends.append((template.joint_names[j], template.joint_names[int(template.parents[j])],
                     (float(off[0]), float(off[1]), float(off[2]))))
    return Naming(order, parent, names, template.name, template.name, ends)


def _mismatch(topo: Topology, template: Skeleton, tree: _Tree, geo: Geometry) -> str:
    n_l, n_t = len(topo.order), len(tree.nodes)
    names = template.joint_names
    if 0 < n_t - n_l <= MAX_MISSING:
        best: tuple[tuple[bool, float], tuple[int, ...]] | None = None
        for merged in itertools.combinations([j for j in tree.nodes if j != 0], n_t - n_l):
            s, m, _, _ = _best(topo, _template_tree(template, merged), 0, geo)
            if m is not None and (best is None or s < best[0]):
                best = (s, merged)
        if best is not None:
            parts = []
            for j in best[1]:
                p = int(template.parents[j])
                parts.append(f"{names[j]}: the {names[p]} and {names[j]} segments never move relative to each "
                             f"other in this take")
            return "; ".join(parts) + "; record a range of motion that moves " + (
                "it" if len(parts) == 1 else "them")
    return (f"template {template.name}: the learned body has {n_l} segments, the template {n_t}, and no "
            "assignment matches its topology; build without --template (generated joint names) or record a "
            "range of motion that moves every joint")


