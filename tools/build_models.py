"""Build the built-in body models from the MakeHuman CC0 assets.

    python tools/build_models.py [--source DIR] [--out mocap/model/data/models.npz]

Reads ``base.obj`` (decimetres, Y up; group ``body`` is the skin), ``default.mhskel``
(joints are vertex groups whose centroid is the joint position) and ``default_weights.mhw``
(skin weights per bone) and writes one compressed .npz with three models (upper_torso,
lower_body, full_body) at two resolutions (paper: decimated to ~3,500 nodes; full).

Coordinates: metres, Z up, by ``(x, y, z) -> 0.1 (x, -z, y)``; the subject faces -Y, the
subject's left (MakeHuman ``.L``) is +X; then shifted so the feet touch z = 0 and the pelvis
centre lies above x = y = 0. The build is deterministic (same input, same output).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import fast_simplification
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mocap.model.body import BodyModel, Morph, rbf_weights

DEG = np.pi / 180.0
X, Y, Z = np.eye(3)
UP, FORWARD = Z, -Y  # subject's up and forward directions at rest

PAPER_TARGET = 3500  # nodes of the paper-resolution models (paper: ~3,500)

# DESIGN section 3: on a retargeted real motion the neck-to-shoulder distance grows from
# 0.18 m (arms down) to 0.215 m (arm raised); the migration morph supplies that growth
SHOULDER_MIGRATION = 0.215 - 0.18  # metres
MIGRATION_RANGE = (0.0, 90.0 * DEG)  # shoulder abduction from rest mapped to t = 0 .. 1
# local RBF shoulder morphs (4.27, 4.28): amplitude along the surface normal and radius
BULGE_AMPLITUDE = 0.012  # metres, top of the shoulder at full arm elevation
FRONT_AMPLITUDE = 0.008  # metres, front of the shoulder at full forward flexion
RBF_RADIUS = 0.05  # metres
RBF_CUTOFF = 1e-3  # basis values below this are set to zero so the morph stays local


# ---------------------------------------------------------------------------- source


def read_source(src: Path):
    verts, faces, group = [], [], None
    with open(src / "base.obj") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("g "):
                group = line.split()[1]
            elif line.startswith("f ") and group == "body":
                faces.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    V = np.asarray(verts, np.float64)
    quads = np.asarray(faces, np.int64)
    skel = json.loads((src / "default.mhskel").read_text())
    weights = json.loads((src / "default_weights.mhw").read_text())["weights"]
    return V, quads, skel, weights


def convert(V):
    """Decimetres, Y up -> metres, Z up: (x, y, z) -> 0.1 (x, -z, y)."""
    return 0.1 * np.stack([V[:, 0], -V[:, 2], V[:, 1]], axis=1)


# ---------------------------------------------------------------------------- models


def arm_segments(p, S):
    return {
        f"{p}_clavicle": [f"clavicle.{S}", f"shoulder01.{S}"],
        f"{p}_upperarm": [f"upperarm01.{S}", f"upperarm02.{S}"],
        f"{p}_forearm": [f"lowerarm01.{S}"],
        f"{p}_hand": [f"lowerarm02.{S}", f"wrist.{S}"],
    }


def leg_segments(p, S):
    return {
        f"{p}_thigh": [f"upperleg01.{S}", f"upperleg02.{S}"],
        f"{p}_shank": [f"lowerleg01.{S}", f"lowerleg02.{S}"],
        f"{p}_foot": [f"foot.{S}"],
    }


SIDES = (("l", "L", 1.0), ("r", "R", -1.0))


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def angle_between(a, b):
    return float(np.arccos(np.clip(np.dot(unit(a), unit(b)), -1.0, 1.0)))


class JointTable:
    """Collects joints in chain order."""

    def __init__(self):
        self.rows = []

    def index(self, name):
        return [r["name"] for r in self.rows].index(name)

    def add(self, name, parent, axis, point, limits_deg, rest_angle=0.0, group=None):
        self.rows.append(dict(
            name=name, parent=-1 if parent is None else self.index(parent), axis=unit(axis),
            point=np.asarray(point, np.float64), limits=np.asarray(limits_deg, np.float64) * DEG,
            rest=rest_angle, group=self.index(group) if group and group != name else len(self.rows)))

    def add_group(self, names, parent, axes, point, limits_deg):
        a1, a2, a3 = (unit(a) for a in axes)
        if abs(np.dot(a1, a2)) > 1e-9 or np.linalg.norm(np.cross(a1, a2) - a3) > 1e-9:
            raise RuntimeError(f"group {names[0]}: axes must be orthonormal and right-handed")
        for k, (n, a, lim) in enumerate(zip(names, (a1, a2, a3), limits_deg)):
            self.add(n, parent if k == 0 else names[k - 1], a, point, lim, group=names[0])


def _group_from(h, towards):
    """Three-axis group (shoulder, hip) from the distal bone direction ``h`` at rest.

    a2 (abduction) turns h towards ``towards`` (up for the arm, outward for the leg),
    a3 (axial rotation) is +-h and a1 = a2 x a3 (flexion). For a3 = s h, a1 x h = -s a2,
    so s = -sign(a2 . forward) makes positive flexion move h forward."""
    a2 = unit(np.cross(h, towards))
    s = -np.sign(np.dot(a2, FORWARD))
    a3 = s * h
    a1 = np.cross(a2, a3)
    return a1, a2, a3


def add_arm(jt: JointTable, J, p, S, sx, parent):
    sc, sh = J[f"clavicle.{S}____head"], J[f"upperarm01.{S}____head"]
    el, wr = J[f"lowerarm01.{S}____head"], J[f"wrist.{S}____head"]
    d = unit(sh - sc)
    # clavicle: elevation moves the shoulder up, protraction moves it forward
    jt.add(f"{p}_clav_elev", parent, np.cross(d, UP), sc, (-15, 40))
    jt.add(f"{p}_clav_prot", f"{p}_clav_elev", np.cross(d, FORWARD), sc, (-30, 30))
    h = unit(el - sh)
    jt.add_group([f"{p}_shoulder_flex", f"{p}_shoulder_abd", f"{p}_shoulder_rot"], f"{p}_clav_prot",
                 _group_from(h, UP), sh, [(-80, 180), (-75, 150), (-90, 90)])
    f = unit(wr - el)
    bend = angle_between(h, f)  # the rest mesh's elbow is a little bent
    jt.add(f"{p}_elbow_flex", f"{p}_shoulder_rot", np.cross(h, f), el,
           (0.0 - bend / DEG, 150.0 - bend / DEG), rest_angle=bend)
    # pronation/supination about the forearm's long axis; positive = supination both sides
    jt.add(f"{p}_forearm_sup", f"{p}_elbow_flex", -sx * f, el, (-90, 90))


def add_leg(jt: JointTable, J, p, S, sx, parent):
    hip, knee, ankle = J[f"upperleg01.{S}____head"], J[f"lowerleg01.{S}____head"], J[f"foot.{S}____head"]
    toes = np.mean([J[f"toe{k}-1.{S}____head"] for k in range(1, 6)], axis=0)
    t = unit(knee - hip)
    jt.add_group([f"{p}_hip_flex", f"{p}_hip_abd", f"{p}_hip_rot"], parent,
                 _group_from(t, sx * X), hip, [(-30, 120), (-30, 50), (-45, 45)])
    s = unit(ankle - knee)
    bend = angle_between(t, s)
    jt.add(f"{p}_knee_flex", f"{p}_hip_rot", np.cross(FORWARD, s), knee,
           (0.0 - bend / DEG, 150.0 - bend / DEG), rest_angle=bend)
    foot3 = toes - ankle
    pf = unit(foot3 - np.dot(foot3, UP) * UP)
    dorsi = np.pi / 2 - angle_between(-s, foot3)  # anatomical 0 = foot at 90 deg to the shank
    jt.add(f"{p}_ankle_dorsi", f"{p}_knee_flex", np.cross(pf, UP), ankle,
           (-50.0 - dorsi / DEG, 30.0 - dorsi / DEG), rest_angle=dorsi)
    jt.add(f"{p}_ankle_inv", f"{p}_ankle_dorsi", -sx * pf, ankle, (-20, 35))


def model_specs(J):
    """name -> (segments {name: owned bones}, JointTable, {segment: joint name}, centres)."""
    specs = {}
    cpos = {
        "pelvis": J["root____tail"], "spine": J["spine03____head"], "neck": J["neck01____head"],
        "head": J["head____head"],
    }
    for p, S, _ in SIDES:
        cpos[f"{p}_shoulder"] = J[f"upperarm01.{S}____head"]
        cpos[f"{p}_elbow"] = J[f"lowerarm01.{S}____head"]
        cpos[f"{p}_wrist"] = J[f"wrist.{S}____head"]
        cpos[f"{p}_hip"] = J[f"upperleg01.{S}____head"]
        cpos[f"{p}_knee"] = J[f"lowerleg01.{S}____head"]
        cpos[f"{p}_ankle"] = J[f"foot.{S}____head"]

    def arm_centres(p):
        return [(f"{p}_shoulder", f"{p}_clavicle", f"{p}_shoulder_flex"),
                (f"{p}_elbow", f"{p}_upperarm", f"{p}_elbow_flex"),
                (f"{p}_wrist", f"{p}_forearm", None)]

    def leg_centres(p):
        return [(f"{p}_hip", "pelvis", f"{p}_hip_flex"), (f"{p}_knee", f"{p}_thigh", f"{p}_knee_flex"),
                (f"{p}_ankle", f"{p}_shank", f"{p}_ankle_dorsi")]

    arm_seg_joint = lambda p: {f"{p}_clavicle": f"{p}_clav_prot", f"{p}_upperarm": f"{p}_shoulder_rot",  # noqa: E731
                               f"{p}_forearm": f"{p}_elbow_flex", f"{p}_hand": f"{p}_forearm_sup"}
    leg_seg_joint = lambda p: {f"{p}_thigh": f"{p}_hip_rot", f"{p}_shank": f"{p}_knee_flex",  # noqa: E731
                               f"{p}_foot": f"{p}_ankle_inv"}

    def trunk_and_arms():
        """Pelvis, torso on a 3-DOF lumbar joint, head on a 3-DOF neck, both 7-DOF arms:
        (segments, joint table, segment joints, centres) shared by upper_torso and full_body."""
        seg = {"pelvis": ["root", "spine05", "spine04", "pelvis.L", "pelvis.R"],
               "torso": ["spine03", "spine02", "spine01"], "head": ["neck01", "neck02", "neck03", "head"]}
        jt = JointTable()
        jt.add_group(["spine_flex", "spine_lat", "spine_rot"], None, (X, Y, Z), cpos["spine"],
                     [(-30, 70), (-35, 35), (-45, 45)])
        jt.add_group(["neck_flex", "neck_lat", "neck_rot"], "spine_rot", (X, Y, Z), cpos["neck"],
                     [(-60, 70), (-45, 45), (-80, 80)])
        sj = {"pelvis": None, "torso": "spine_rot", "head": "neck_rot"}
        cen = [("pelvis", "pelvis", None), ("spine", "pelvis", "spine_flex"), ("neck", "torso", "neck_flex"),
               ("head", "head", None)]
        for p, S, sx in SIDES:
            seg.update(arm_segments(p, S))
            add_arm(jt, J, p, S, sx, "spine_rot")
            sj.update(arm_seg_joint(p))
            cen += arm_centres(p)
        return seg, jt, sj, cen

    # upper_torso: the paper's arms (2 x 7) on a 3-DOF lumbar joint and a 3-DOF neck, 26 DOF.
    # The paper's 21-DOF torso has one spine joint and the head fixed to the chest; on real
    # motions the chest's lateral bend and twist and the head's turn then go into the root
    # and the shoulders: measured on CMU 14_14 jumping jacks with given masks (frames 0-13,
    # arms hanging), elbow flexion RMS 12.7 deg and mean joint error 10.7 mm with 21 DOF,
    # 0.3-0.8 deg and 2.4 mm with these 26.
    seg, jt, sj, cen = trunk_and_arms()
    cen += [("l_hip", "pelvis", None), ("r_hip", "pelvis", None)]
    specs["upper_torso"] = (seg, jt, sj, cen)

    # lower_body: pelvis root and two 6-DOF legs
    seg = {"pelvis": ["root", "pelvis.L", "pelvis.R"]}
    jt = JointTable()
    sj = {"pelvis": None}
    cen = [("pelvis", "pelvis", None)]
    for p, S, sx in SIDES:
        seg.update(leg_segments(p, S))
        add_leg(jt, J, p, S, sx, None)
        sj.update(leg_seg_joint(p))
        cen += leg_centres(p)
    specs["lower_body"] = (seg, jt, sj, cen)

    # full_body: spine 3, neck/head 3, arms 2 x 7, legs 2 x 6 -> 6 + 32 = 38 DOF
    seg, jt, sj, cen = trunk_and_arms()
    for p, S, sx in SIDES:
        seg.update(leg_segments(p, S))
        add_leg(jt, J, p, S, sx, None)
        sj.update(leg_seg_joint(p))
        cen += leg_centres(p)
    specs["full_body"] = (seg, jt, sj, cen)
    return specs, cpos


# ---------------------------------------------------------------------------- mesh work


def bone_owner(skel, seg_bones):
    """bone -> segment index: a bone the model keeps, else its nearest kept ancestor."""
    owned = {b: i for i, bones in enumerate(seg_bones.values()) for b in bones}
    out = {}
    for b in skel["bones"]:
        k = b
        while k is not None and k not in owned:
            k = skel["bones"][k]["parent"]
        if k is None:
            raise RuntimeError(f"bone {b} has no kept ancestor")
        out[b] = owned[k]
    return out


def _has_ancestor(skel, bone, names):
    while bone is not None:
        if bone in names:
            return True
        bone = skel["bones"][bone]["parent"]
    return False


def segment_weights(n_vert, weights, owner, n_seg):
    W = np.zeros((n_vert, n_seg))
    for bone, pairs in weights.items():
        if not pairs:
            continue
        pv = np.asarray(pairs, np.float64)
        vi = pv[:, 0].astype(np.int64)
        keep = vi < n_vert
        np.add.at(W, (vi[keep], owner[bone]), pv[keep, 1])
    return W


def skin_from_weights(W):
    """Top-4 segments per vertex, renormalised; rows without weight get their nearest
    weighted neighbour's weights (handled by the caller)."""
    order = np.argsort(-W, axis=1, kind="stable")[:, :4]
    w = np.take_along_axis(W, order, axis=1)
    w = np.where(w > 1e-6, w, 0.0)
    w = w / w.sum(1, keepdims=True)
    idx = np.where(w > 0, order, 0)
    return idx.astype(np.int32), w.astype(np.float32), order[:, 0].astype(np.int32)


def boundary_vertices(faces, n):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    mask = np.zeros(n, bool)
    mask[uniq[count == 1].ravel()] = True
    return mask


def compact(V, faces):
    used = np.unique(faces)
    remap = -np.ones(V.shape[0], np.int64)
    remap[used] = np.arange(used.size)
    return used, remap[faces]


def decimate(V, F, target):
    """Quadric decimation to about ``target`` vertices (fast-simplification)."""
    reduction = 1.0 - target / V.shape[0]
    for _ in range(6):
        Vd, Fd = fast_simplification.simplify(V.astype(np.float64), F.astype(np.int64), target_reduction=reduction)
        Vd, Fd = np.asarray(Vd), np.asarray(Fd)
        # decimation can leave a few stray or duplicated faces: keep the largest piece
        tm = trimesh.Trimesh(Vd, Fd, process=False)
        tm.update_faces(tm.unique_faces())
        comps = trimesh.graph.connected_components(tm.face_adjacency, nodes=np.arange(len(tm.faces)))
        Fd = np.asarray(tm.faces)[np.sort(max(comps, key=len))]
        used, Fd = compact(Vd, Fd)
        Vd = Vd[used]
        n = Vd.shape[0]
        if abs(n - target) <= 150:
            break
        reduction = 1.0 - (1.0 - reduction) * target / n
    return Vd, Fd


# ---------------------------------------------------------------------------- morphs


def shoulder_morphs(V, F, jt, cpos, J):
    normals = trimesh.Trimesh(V, F, process=False).vertex_normals
    tree = cKDTree(V)
    morphs = []
    names = [r["name"] for r in jt.rows]
    for p, S, _ in SIDES:
        if f"{p}_shoulder_abd" not in names:
            continue
        sh = cpos[f"{p}_shoulder"]
        g = jt.index(f"{p}_shoulder_flex")
        # joint migration: the shoulder joint moves away from the neck as the arm rises
        u = unit(sh - cpos["neck"])
        delta = SHOULDER_MIGRATION * u
        joff = np.zeros((len(names), 3))
        joff[g : g + 3] = delta
        r = rbf_weights(V, sh, (RBF_RADIUS * 1.6,) * 3)
        r[r < RBF_CUTOFF] = 0.0
        morphs.append(Morph(f"{p}_shoulder_migration", (r[:, None] * delta).astype(np.float32),
                            joff.astype(np.float32), jt.index(f"{p}_shoulder_abd"),
                            np.asarray(MIGRATION_RANGE, np.float32), "linear"))
        # local RBF morphs (4.27, 4.28) along the surface normal, steered by the shoulder angle
        for tag, direction, dof, amp, weighting in (
            ("bulge", UP, f"{p}_shoulder_abd", BULGE_AMPLITUDE, "square"),
            ("front", FORWARD, f"{p}_shoulder_flex", FRONT_AMPLITUDE, "sqrt"),
        ):
            probe = sh + 0.08 * direction
            centre = V[tree.query(probe)[1]]
            r = rbf_weights(V, centre, (RBF_RADIUS,) * 3)
            r[r < RBF_CUTOFF] = 0.0
            off = amp * r[:, None] * normals
            morphs.append(Morph(f"{p}_shoulder_{tag}", off.astype(np.float32), np.zeros((len(names), 3), np.float32),
                                jt.index(dof), np.asarray((0.0, 90.0 * DEG), np.float32), weighting))
    return morphs


# ---------------------------------------------------------------------------- build


def build(src: Path) -> dict:
    Vall, quads, skel, weights = read_source(src)
    P = convert(Vall)
    n_body = int(quads.max()) + 1  # the body group uses the first vertices of the file
    joints_raw = {k: P[np.asarray(v)].mean(0) for k, v in skel["joints"].items()}
    floor = P[:n_body, 2].min()
    pelvis = joints_raw["root____tail"]
    offset = np.array([-pelvis[0], -pelvis[1], -floor])
    P = P + offset
    J = {k: v + offset for k, v in joints_raw.items()}
    V = P[:n_body]
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    mesh = trimesh.Trimesh(V, tris, process=False)
    if mesh.volume < 0:
        tris = tris[:, ::-1]
    specs, cpos = model_specs(J)

    midline = V[np.abs(V[:, 0]) < 0.005]
    z_crotch = midline[:, 2].min()
    cuts = {
        "upper_torso": ("above", z_crotch - 0.02),  # just below the hips
        "lower_body": ("below", cpos["spine"][2]),  # the waist, at the backbone joint
        "full_body": (None, None),
    }

    arm_bones = [b for b in skel["bones"] if _has_ancestor(skel, b, ("clavicle.L", "clavicle.R"))]
    arm_weight = np.zeros(n_body)
    for b in arm_bones:
        for v, w in weights.get(b, []):
            if v < n_body:
                arm_weight[v] += w
    arm_mask = arm_weight > 0.5

    out = {}
    for name, (seg, jt, sj, cen) in specs.items():
        seg_names = list(seg)
        owner = bone_owner(skel, seg)
        W = segment_weights(n_body, weights, owner, len(seg_names))
        kind, zc = cuts[name]
        fz = V[tris][:, :, 2]
        keep = np.ones(len(tris), bool) if kind is None else (
            np.all(fz >= zc, axis=1) if kind == "above" else np.all(fz <= zc, axis=1))
        if name == "lower_body":
            # the hanging arms reach below the waist: leave them out
            keep &= ~np.any(arm_mask[tris], axis=1)
        used, Fm = compact(V, tris[keep])
        Vm, Wm = V[used], W[used]
        # vertices without any MakeHuman weight (none expected) take their neighbour's
        empty = Wm.sum(1) <= 0
        if np.any(empty):
            t = cKDTree(Vm[~empty])
            Wm[empty] = Wm[~empty][t.query(Vm[empty])[1]]
        skin_i, skin_w, vseg = skin_from_weights(Wm)
        for res in ("full", "paper"):
            if res == "full":
                Vr, Fr, si, sw, vs = Vm, Fm, skin_i, skin_w, vseg
            else:
                Vr, Fr = decimate(Vm, Fm, PAPER_TARGET)
                nn = cKDTree(Vm).query(Vr)[1]  # per-vertex attributes from the full mesh
                si, sw, vs = skin_i[nn], skin_w[nn], vseg[nn]
            bnd = boundary_vertices(Fr, Vr.shape[0])
            face_open = np.any(bnd[Fr], axis=1)
            J_n = len(jt.rows)
            parent = np.array([r["parent"] for r in jt.rows], np.int32)
            seg_joint = np.array([-1 if sj[s] is None else jt.index(sj[s]) for s in seg_names], np.int32)
            chains = []
            for j in seg_joint:
                c, k = [], int(j)
                while k >= 0:
                    c.append(k)
                    k = int(parent[k])
                chains.append(c[::-1])
            width = max(1, max(len(c) for c in chains))
            chain = np.full((len(seg_names), width), -1, np.int32)
            for s, c in enumerate(chains):
                chain[s, : len(c)] = c
            morphs = shoulder_morphs(Vr, Fr, jt, cpos, J)
            model = BodyModel(
                name=name, resolution=res,
                rest_vertices=Vr.astype(np.float32), faces=Fr.astype(np.int32),
                segment_names=seg_names, vertex_segment=vs.astype(np.int32),
                skin_index=si.astype(np.int32), skin_weight=sw.astype(np.float32),
                joint_names=[r["name"] for r in jt.rows], joint_parent=parent,
                joint_axis=np.array([r["axis"] for r in jt.rows], np.float32),
                joint_point=np.array([r["point"] for r in jt.rows], np.float32),
                joint_limits=np.array([r["limits"] for r in jt.rows], np.float32),
                joint_group=np.array([r["group"] for r in jt.rows], np.int32),
                joint_rest_angle=np.array([r["rest"] for r in jt.rows], np.float32),
                segment_joint=seg_joint, chain=chain,
                centre_names=[c[0] for c in cen],
                centre_rest=np.array([cpos[c[0]] for c in cen], np.float32),
                centre_segment=np.array([seg_names.index(c[1]) for c in cen], np.int32),
                centre_joint=np.array([-1 if c[2] is None else jt.index(c[2]) for c in cen], np.int32),
                face_open=face_open, morphs=morphs, skinning="blend",
                source_offset=offset.astype(np.float64),
                notes=f"MakeHuman CC0 base mesh; {res} resolution; built by tools/build_models.py",
            )
            # group axes are normalised in float64 then stored float32: re-orthonormalise check
            model.validate()
            out.update(model.to_arrays(prefix=f"{name}/{res}/"))
            print(f"{name:12s} {res:6s} V={Vr.shape[0]:6d} F={Fr.shape[0]:6d} J={J_n:2d} dof={model.n_dofs} "
                  f"open faces={int(face_open.sum())} morphs={len(morphs)}")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/makehuman")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "mocap/model/data/models.npz")
    args = ap.parse_args()
    if not (args.source / "base.obj").is_file():
        raise SystemExit(f"no base.obj in {args.source}; pass --source with the MakeHuman folder")
    arrays = build(args.source)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
