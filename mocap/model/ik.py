"""Inverse kinematics of a body model to 3D joint centres (and guide points).

Frame by frame, damped Gauss-Newton (Levenberg-Marquardt) on the squared distances between
model points and their targets, warm-started from the previous frame. The linearisation is
the paper's (3.1.2, 3.1.3) with point-point instead of point-line residuals: at the current
pose a model point ``X`` moves by

- root twist ``(omega, v)``: ``dX = omega x X + v`` (3.9, the update ``M <- exp(xi^) M``),
- joint ``k`` on the point's chain: ``dX/dtheta_k = a'_k x (X - q'_k)`` with the axis and
  point moved by the chain before the joint (4.21); the three joints of a group use the
  group's solver axes (the rest axes moved by the transform before the group) through
  the group's point, matching :func:`mocap.model.apply_update`'s exponential-map increment.

The normal equations add, per joint DOF, ``prior * (theta + dtheta - theta_prev)^2`` (a pull
toward the previous frame, or toward ``init`` on the first frame) so that DOFs the targets
do not see (axial twists with no guide point) stay where they were, and an LM damping
term ``lam * diag(JtJ)`` adapted by the cost. Joint limits are enforced by
``apply_update``'s clamp after every step.

Only the skeleton is posed here: the model is stripped of its vertices first (the centres
do not depend on them), so a step costs a few joint transforms.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from mocap.geometry import hat
from mocap.model.body import BodyModel, Morph, apply_update, pose

__all__ = ["IKError", "IKResult", "Guide", "fit_joint_centres", "scale_model", "reshape_model",
           "segment_frames", "rigid_align"]

_DEFAULT_PRIOR = 1e-6  # m^2 per rad^2: one radian away from the previous frame costs as 1 mm
_TORSO = ("pelvis", "spine", "neck", "l_hip", "r_hip", "l_shoulder", "r_shoulder")
# centre pairs joined by one rigid bone in every built-in model
# pairs of centres whose distance no pose changes (the scale fit). Not the shoulder-elbow
# pairs: the shoulder centre rides on the clavicle, off the upper arm's pivot, so their
# distance follows the arm (jumping jacks, arms lowered: 7 % shorter than at rest, which
# biased the fitted scale of a template-size subject to 0.973 for upper_torso)
_BONES = (("l_elbow", "l_wrist"), ("r_elbow", "r_wrist"),
          ("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("r_hip", "r_knee"), ("r_knee", "r_ankle"),
          ("l_hip", "r_hip"), ("pelvis", "spine"), ("neck", "head"))


class IKError(ValueError):
    """Targets, names or options that the inverse kinematics cannot use."""


@dataclass(frozen=True)
class Guide:
    """A model point rigidly attached to a segment, fitted like a joint centre."""

    name: str  # target name it is matched to, e.g. "l_thumb"
    segment: int  # segment index of the model that carries it
    rest: tuple  # (3,) metres, the point at the model's rest pose


@dataclass
class IKResult:
    """Per-frame fit of a model to joint-centre targets."""

    M: np.ndarray  # (F, 4, 4) float64, root motion per frame
    theta: np.ndarray  # (F, J) float64, radians, joint angles per frame (within limits)
    residual_mm: np.ndarray  # (F,) float64, mm, weighted RMS distance of fitted points to targets
    centres: np.ndarray  # (F, Nm, 3) float64, metres, model centres (model.centre_names order)
    points: np.ndarray  # (F, N, 3) float64, metres, model points matched to ``names``
    names: list  # (N,) target names that were fitted (centres and guides)
    iterations: np.ndarray  # (F,) int64, solver iterations per frame
    scale: float = 1.0  # uniform body scale fitted (1.0 unless scale=True)
    model: BodyModel | None = field(default=None, repr=False)  # the (scaled) model fitted


def scale_model(model: BodyModel, s: float) -> BodyModel:
    """A copy of ``model`` uniformly scaled by ``s`` about the origin (feet stay at z = 0)."""
    morphs = [dataclasses.replace(m, vertex_offset=m.vertex_offset * s, joint_offset=m.joint_offset * s)
              for m in model.morphs]
    return dataclasses.replace(
        model, rest_vertices=(model.rest_vertices * s).astype(np.float32),
        joint_point=(model.joint_point * s).astype(np.float32),
        centre_rest=(model.centre_rest * s).astype(np.float32), morphs=morphs,
    )


def segment_frames(model: BodyModel):
    """Per segment: its parent segment (-1 for the root), base point and unit bone axis.

    The base is the point of the joint that moves the segment, or, where that point is the
    parent's base too (the forearm's supination axis runs through the elbow), the parent's
    tip; the root's base is the pelvis centre (else its vertex centroid). The tip is the
    joint centre the segment carries farthest from its base (the forearm carries the wrist),
    else the centroid of the vertices it dominates; the root's axis is vertical. Returns
    (parent (S,), base (S, 3), axis (S, 3)), rest pose, metres."""
    S = model.n_segments
    seg_of_joint = {int(model.segment_joint[s]): s for s in range(S) if model.segment_joint[s] >= 0}
    roots = [s for s in range(S) if model.segment_joint[s] < 0]
    root = roots[0] if roots else -1
    V = np.asarray(model.rest_vertices, np.float64)
    C = np.asarray(model.centre_rest, np.float64)
    parent = np.full(S, -1, np.int64)
    for s in range(S):
        j = int(model.segment_joint[s])
        if j < 0:
            continue
        pj = int(model.joint_parent[j])
        while pj >= 0 and seg_of_joint.get(pj, s) == s:  # up the chain to the parent's joint
            pj = int(model.joint_parent[pj])
        parent[s] = seg_of_joint[pj] if pj >= 0 else root

    def centroid(s):
        sel = model.vertex_segment == s
        return V[sel].mean(axis=0) if np.any(sel) else None

    base = np.zeros((S, 3))
    axis = np.zeros((S, 3))
    tip = np.zeros((S, 3))
    order = _parents_first(parent)
    for s in order:
        if parent[s] < 0:
            if "pelvis" in model.centre_names:
                base[s] = C[model.centre_names.index("pelvis")]
            elif centroid(s) is not None:
                base[s] = centroid(s)
        else:
            q = np.asarray(model.joint_point[model.segment_joint[s]], np.float64)
            base[s] = tip[parent[s]] if np.linalg.norm(q - base[parent[s]]) < 1e-4 else q
        own = [C[i] for i in range(len(C)) if model.centre_segment[i] == s
               and np.linalg.norm(C[i] - base[s]) > 1e-2]
        if own:
            tip[s] = max(own, key=lambda c: np.linalg.norm(c - base[s]))
        elif centroid(s) is not None:
            tip[s] = centroid(s)
        else:
            tip[s] = base[s] + np.array([0.0, 0.0, 0.1])
        d = np.array([0.0, 0.0, 1.0]) if parent[s] < 0 else tip[s] - base[s]
        n = np.linalg.norm(d)
        axis[s] = d / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])
    return parent, base, axis


def _parents_first(parent) -> list:
    order, seen = [], set()
    while len(order) < len(parent):
        added = False
        for s in range(len(parent)):
            if s not in seen and (parent[s] < 0 or parent[s] in seen):
                order.append(s)
                seen.add(s)
                added = True
        if not added:
            raise IKError("the segments' parents form a cycle")
    return order


def _per_segment(model: BodyModel, values, what: str) -> np.ndarray:
    out = np.ones(model.n_segments)
    if values is None:
        return out
    if np.isscalar(values):
        values = {n: float(values) for n in model.segment_names}
    for name, v in dict(values).items():
        if name not in model.segment_names:
            raise IKError(f"{what}: {name!r} is not a segment of model {model.name!r} "
                          f"(segments: {', '.join(model.segment_names)})")
        if not (np.isfinite(v) and 0.2 < v < 5.0):
            raise IKError(f"{what}[{name!r}] = {v}: a factor must be finite and within 0.2 .. 5")
        out[model.segment_names.index(name)] = float(v)
    return out


def reshape_model(model: BodyModel, lengths=None, girth=None) -> BodyModel:
    """A copy of ``model`` of another build: each segment stretched along its bone axis by
    ``lengths[segment]`` and about that axis by ``girth[segment]`` (dicts of segment name to
    factor, or one factor for every segment; 1 = unchanged; :func:`segment_frames` defines
    bases and axes). Each segment's rest geometry goes through the affine map
    ``A_s(x) = b'_s + (f_s a a^T + g_s (I - a a^T)) (x - b_s)`` (base ``b``); a child's base moves with
    its parent's map, so the joints stay connected; vertices blend their segments' maps with
    their skin weights, joint centres follow the segment that carries them. Morph offsets
    are kept. A model with feet is then shifted so that its lowest foot vertex keeps its
    height (the feet stay on the floor); one without (``upper_torso``) keeps its root in place."""
    f = _per_segment(model, lengths, "lengths")
    g = _per_segment(model, girth, "girth")
    parent, base, axis = segment_frames(model)
    S = model.n_segments
    L = np.array([f[s] * np.outer(axis[s], axis[s]) + g[s] * (np.eye(3) - np.outer(axis[s], axis[s]))
                  for s in range(S)])
    new_base = base.copy()
    order = _parents_first(parent)

    def A(s, X):
        return new_base[s] + (X - base[s]) @ L[s].T

    for s in order:
        if parent[s] >= 0:
            new_base[s] = A(parent[s], base[s])
    # joint points: a joint that moves segment s and not its parent sits on the parent (at s's
    # base, or at the elbow for the hand's supination), so it moves with the parent's map
    jp = np.asarray(model.joint_point, np.float64).copy()
    for s in order:
        if parent[s] < 0:
            continue
        own = set(int(j) for j in model.chain[s] if j >= 0) - set(int(j) for j in model.chain[parent[s]] if j >= 0)
        for j in own:
            jp[j] = A(parent[s], model.joint_point[j])
    V = np.asarray(model.rest_vertices, np.float64)
    idx, w = model.effective_skin()
    newV = np.zeros_like(V)
    for k in range(idx.shape[1]):
        for s in np.unique(idx[:, k]):
            sel = (idx[:, k] == s) & (w[:, k] > 0)
            if np.any(sel):
                newV[sel] += w[sel, k, None] * A(int(s), V[sel])
    C = np.asarray(model.centre_rest, np.float64)
    newC = np.array([A(int(model.centre_segment[i]), C[i]) for i in range(len(C))]).reshape(C.shape)
    feet = np.isin(model.vertex_segment, [i for i, n in enumerate(model.segment_names) if n.endswith("foot")])
    if np.any(feet):  # the lowest foot vertex keeps its height (the feet stay on the floor)
        drop = np.array([0.0, 0.0, newV[feet, 2].min() - V[feet, 2].min()])
        newV, jp, newC = newV - drop, jp - drop, newC - drop
    return dataclasses.replace(model, rest_vertices=newV.astype(np.float32), joint_point=jp.astype(np.float32),
                               centre_rest=newC.astype(np.float32))


def _skeleton(model: BodyModel) -> BodyModel:
    """The model without vertices: same joints, centres and joint migrations."""
    morphs = [Morph(m.name, np.zeros((0, 3), np.float32), m.joint_offset, m.dof, m.angle_range, m.weighting)
              for m in model.morphs]
    return dataclasses.replace(
        model, rest_vertices=np.zeros((0, 3), np.float32), vertex_segment=np.zeros(0, np.int32),
        skin_index=np.zeros((0, 4), np.int32), skin_weight=np.zeros((0, 4), np.float32), morphs=morphs,
    )


def rigid_align(src, dst, weights=None) -> np.ndarray:
    """The rigid motion (4, 4) that best maps points ``src`` (N, 3) onto ``dst`` (N, 3)
    in the weighted least-squares sense (Kabsch; no reflection)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = ((src - cs) * w[:, None]).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = cd - R @ cs
    return M


class _Problem:
    """Model points matched to targets: which segment carries each and how to read it."""

    def __init__(self, model: BodyModel, names, guides):
        self.model = model
        guide_by_name = {g.name: g for g in guides}
        self.kind, self.ref, self.segment = [], [], []
        for name in names:
            if name in model.centre_names:
                n = model.centre_names.index(name)
                self.kind.append(0)
                self.ref.append(n)
                self.segment.append(int(model.centre_segment[n]))
            elif name in guide_by_name:
                g = guide_by_name[name]
                if not 0 <= g.segment < model.n_segments:
                    raise IKError(f"guide {name!r} names segment {g.segment}; the model has {model.n_segments}")
                self.kind.append(1)
                self.ref.append(np.asarray(g.rest, np.float64))
                self.segment.append(int(g.segment))
            else:
                raise IKError(
                    f"target {name!r} is neither a centre of model {model.name!r}"
                    f" ({', '.join(model.centre_names)}) nor a guide; drop it or pass a Guide"
                )
        # DOF columns per point: joints on the chain of its segment
        J = model.n_joints
        self.mask = np.zeros((len(names), J), bool)
        for i, s in enumerate(self.segment):
            chain = model.chain[s]
            self.mask[i, chain[chain >= 0]] = True

    def points(self, posed) -> np.ndarray:
        out = np.empty((len(self.kind), 3))
        for i, (kind, ref, s) in enumerate(zip(self.kind, self.ref, self.segment)):
            if kind == 0:
                out[i] = posed.centres[ref]
            else:
                T = posed.T_segment[s]
                out[i] = T[:3, :3] @ ref + T[:3, 3]
        return out

    def jacobian(self, posed, X) -> np.ndarray:
        """(N, 3, 6 + J) derivative of the points w.r.t. [omega, v, dtheta]."""
        model = self.model
        N, J = X.shape[0], model.n_joints
        Jac = np.zeros((N, 3, 6 + J))
        Jac[:, :, :3] = -hat(X)  # omega x X
        Jac[:, :, 3:6] = np.eye(3)
        # solver axes are the group axes for groups and the moved axes a'_k otherwise
        axes = posed.solver_axes
        pts = posed.points[model.joint_group]  # the group's point (own point for single joints)
        cols = np.cross(axes[None, :, :], X[:, None, :] - pts[None, :, :])  # (N, J, 3)
        cols *= self.mask[:, :, None]
        Jac[:, :, 6:] = np.swapaxes(cols, 1, 2)
        return Jac


def fit_joint_centres(
    model: BodyModel,
    names,
    targets,
    *,
    init=None,
    weights=None,
    guides=(),
    prior: float = _DEFAULT_PRIOR,
    max_iter: int = 30,
    first_max_iter: int = 200,
    tol: float = 1e-7,
    rtol: float = 1e-4,
    scale: bool = False,
) -> IKResult:
    """Fit ``model`` to target points frame by frame.

    ``names`` (N,) target names: model centres (``model.centre_names``) or guide names;
    ``targets`` (F, N, 3) metres, world; NaN rows mark a target missing in a frame.
    ``init``: (M (4, 4), theta (J,)) pose to start the first frame from; default: the rest
    pose rigidly aligned to the torso targets. ``weights`` (N,) per-target weights (default
    1). ``guides``: :class:`Guide` points for names that are not model centres. ``prior``
    (m^2/rad^2) pull of each joint angle toward the previous frame's value. ``max_iter``
    (``first_max_iter`` for the first frame) LM iterations; stop when the step's largest
    entry is below ``tol`` (rad or m) or the cost fell by less than ``rtol`` of itself. ``scale=True`` first fits one uniform body
    scale from the first frame (ratio of target to model bone lengths between the named
    centres) and fits the scaled model (returned in the result).
    """
    names = list(names)
    targets = np.asarray(targets, np.float64)
    if targets.ndim == 2:
        targets = targets[None]
    if targets.ndim != 3 or targets.shape[1:] != (len(names), 3):
        raise IKError(f"targets must be (F, {len(names)}, 3) for {len(names)} names, got {targets.shape}")
    F, N = targets.shape[:2]
    w = np.ones(N) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (N,) or np.any(w < 0):
        raise IKError(f"weights must be {N} non-negative numbers, got shape {w.shape}")
    if not prior >= 0:
        raise IKError(f"prior must be >= 0, got {prior}")

    s = 1.0
    if scale:
        s = _fit_scale(model, names, targets[0])
        model = scale_model(model, s)
    skel = _skeleton(model)
    problem = _Problem(skel, names, guides)

    if init is None:
        M0, th0 = _initial_pose(skel, problem, names, targets[0], w)
    else:
        M0 = np.asarray(init[0], np.float64)
        th0 = np.clip(np.asarray(init[1], np.float64), model.joint_limits[:, 0], model.joint_limits[:, 1])

    J = model.n_joints
    out_M = np.empty((F, 4, 4))
    out_th = np.empty((F, J))
    out_res = np.empty(F)
    out_pts = np.empty((F, N, 3))
    out_c = np.empty((F, len(model.centre_names), 3))
    out_it = np.zeros(F, np.int64)
    M, th = M0, th0
    for f in range(F):
        valid = np.all(np.isfinite(targets[f]), axis=1)
        wf = np.where(valid, w, 0.0)
        tf = np.where(valid[:, None], targets[f], 0.0)
        M, th, it = _solve_frame(skel, problem, tf, wf, M, th, prior, first_max_iter if f == 0 else max_iter, tol, rtol)
        posed = pose(skel, M, th)
        X = problem.points(posed)
        d2 = np.sum((X - tf) ** 2, axis=1)
        out_M[f], out_th[f], out_pts[f], out_c[f], out_it[f] = M, th, X, posed.centres, it
        out_res[f] = 1000.0 * np.sqrt(np.sum(wf * d2) / max(np.sum(wf), 1e-12))
    return IKResult(M=out_M, theta=out_th, residual_mm=out_res, centres=out_c, points=out_pts,
                    names=names, iterations=out_it, scale=s, model=model)


def _initial_pose(model, problem, names, target, w):
    """Rest pose, root rigidly aligned to the torso targets (all targets if too few)."""
    th = np.clip(np.zeros(model.n_joints), model.joint_limits[:, 0], model.joint_limits[:, 1])
    X = problem.points(pose(model, np.eye(4), th))
    ok = np.all(np.isfinite(target), axis=1) & (w > 0)
    torso = np.array([n in _TORSO for n in names]) & ok
    use = torso if torso.sum() >= 3 else ok
    if use.sum() < 3:
        raise IKError("need at least three targets in the first frame to place the root")
    return rigid_align(X[use], target[use], w[use]), th


def _fit_scale(model, names, target) -> float:
    """Uniform scale: the median ratio of target to model segment lengths (pairs of
    centres on one bone, which no pose changes)."""
    pos = {n: target[i] for i, n in enumerate(names) if np.all(np.isfinite(target[i]))}
    rest = {n: model.centre_rest[k].astype(np.float64) for k, n in enumerate(model.centre_names)}
    dt, dm = [], []
    for a, b in _BONES:
        if a in pos and b in pos and a in rest and b in rest:
            dt.append(np.linalg.norm(pos[a] - pos[b]))
            dm.append(np.linalg.norm(rest[a] - rest[b]))
    if not dt:
        raise IKError(f"scale=True needs both ends of at least one bone among the targets: {_BONES}")
    dt, dm = np.array(dt), np.array(dm)
    # the median ratio: joint centres from another system (markers, a video keypoint
    # detector) place some centres differently from this model, and one such pair must
    # not set the scale of the whole body
    s = float(np.median(dt / dm))
    if not 0.7 <= s <= 1.4:
        import warnings

        warnings.warn(f"fitted body scale {s:.2f} is implausible (bone ratios {np.round(dt / dm, 2).tolist()}); "
                      "keeping the model's size: check the joint centres' units (metres) and names")
        return 1.0
    return s


def _solve_frame(model, problem, target, w, M, th, prior, max_iter, tol, rtol):
    J = model.n_joints
    lo, hi = model.joint_limits[:, 0].astype(np.float64), model.joint_limits[:, 1].astype(np.float64)
    th_ref = th.copy()
    sw = np.sqrt(w)

    def cost_of(posed, th_now):
        X = problem.points(posed)
        r = (X - target) * sw[:, None]
        return float(np.sum(r * r) + prior * np.sum((th_now - th_ref) ** 2)), X

    posed = pose(model, M, th)
    cost, X = cost_of(posed, th)
    lam = 1e-3
    it = 0
    for it in range(1, max_iter + 1):
        Jac = problem.jacobian(posed, X) * sw[:, None, None]
        A = np.einsum("nia,nib->ab", Jac, Jac)
        g = np.einsum("nia,ni->a", Jac, (X - target) * sw[:, None])
        A[6:, 6:] += prior * np.eye(J)
        g[6:] += prior * (th - th_ref)
        diag = np.diag(A).copy() + 1e-9
        # active set: a joint at a limit whose step would go further out is held this
        # iteration, so the others are solved knowing it will not move (the clamp alone
        # makes the coupled step wrong and the fit crawl)
        free = np.ones(6 + J, bool)
        improved = False
        while lam < 1e8:
            for _ in range(3):
                Af = A + lam * np.diag(diag)
                Af[~free, :] = 0.0
                Af[:, ~free] = 0.0
                Af[~free, ~free] = 1.0
                delta = -np.linalg.solve(Af, np.where(free, g, 0.0))
                d = delta[6:]
                push = ((th <= lo + 1e-9) & (d < 0)) | ((th >= hi - 1e-9) & (d > 0))
                if not np.any(push & free[6:]):
                    break
                free[6:] &= ~push
            M_new, th_new = apply_update(model, M, th, delta)
            posed_new = pose(model, M_new, th_new)
            cost_new, X_new = cost_of(posed_new, th_new)
            if cost_new <= cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        step = np.max(np.abs(delta))
        M, th, posed, X = M_new, th_new, posed_new, X_new
        # relative decrease: limit clamps make the last per-mille of cost crawl for ever
        converged = cost - cost_new <= rtol * cost + 1e-12 or step < tol
        cost = cost_new
        lam = max(lam / 10.0, 1e-7)
        if converged:
            break
    return M, th, it
