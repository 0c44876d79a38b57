"""UsdSkel: skinned prims deform where they are displayed, the skeleton's rest pose.

A prim bound to a Skeleton (UsdSkelBindingAPI, under a SkelRoot) is displayed with
linear blend skinning, in row-vector convention::

    x_w = x_b · G · (Σ_j w_j S_j) · K,    S_j = B_j⁻¹ · R_j

x_b the authored (bind-space) points, G the ``geomBindTransform``, B_j joint j's bind
transform, R_j its rest transform in skeleton space, w_j the point's normalised joint
weights, K the skeleton's local-to-world (the prim's own transform is not used). Per
point this is one affine matrix A = G · (Σ_j w_j S_j) · K, a blend of rigid motions and
in general not rigid itself.

Reading: the rig sees x_b · A (the displayed rest pose). Writing: the deformed world
points x_w' go back through A⁻¹ - the inverse of the blended matrix, not a blend of
inverses - so skinning the written points at rest gives exactly x_w'. The skeleton
follows: joint j's rest transform moves by X_j, the rigid part of the MLS transform at
the joint (R_j' = R_j · X_j, written as joint-local ``restTransforms``), and its bind
transform by the same motion carried into the bind pose (B_j' = R_j' · S_j⁻¹). Every
skinning transform S_j is therefore unchanged, so the rest display is exactly the MLS
result, and an animation (which replaces the rest transforms) moves each part about its
moved joint with the part's new shape.

Refused (the prim is skipped with a reason): dual-quaternion skinning, joint indices
outside the skeleton, a skeleton without a bind pose. Blend shapes are not applied (at
the rest pose no blend-shape weights are animated).
"""

import numpy as np

from ..scene_common import SkinBinding, invertible_rows  # noqa: F401 (re-exported)

DUAL_QUATERNION = "dualQuaternion"


def _pxr():
    from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt
    return Gf, Usd, UsdGeom, UsdSkel, Vt


def _matrices(gf_array):
    """Vt.Matrix4dArray -> (n, 4, 4) float64."""
    return np.array(gf_array, dtype=np.float64).reshape(-1, 4, 4)


def skin_bindings(stage, predicate):
    """{prim path: SkinBinding} for every prim UsdSkel skins on ``stage`` (under a
    SkelRoot, bound to a Skeleton, with joint influences)."""
    _, Usd, _, UsdSkel, _ = _pxr()
    cache = UsdSkel.Cache()
    found = {}
    for prim in Usd.PrimRange.Stage(stage, predicate):
        if not prim.IsA(UsdSkel.Root):
            continue
        root = UsdSkel.Root(prim)
        cache.Populate(root, predicate)
        for binding in cache.ComputeSkelBindings(root, predicate):
            skel = binding.GetSkeleton()
            skel_query = cache.GetSkelQuery(skel)
            for query in binding.GetSkinningTargets():
                path = str(query.GetPrim().GetPath())
                skin = SkinBinding(path, str(skel.GetPrim().GetPath()), query=query,
                                   skel_query=skel_query)
                skin.skip = _refusal(query, skel_query)
                found[path] = skin
    return found


def _refusal(query, skel_query):
    if not query.HasJointInfluences():
        return "skinned prim without joint influences"
    if hasattr(query, "GetSkinningMethod") and query.GetSkinningMethod() == DUAL_QUATERNION:
        return "dual-quaternion skinning is not supported (linear blend skinning only)"
    if not skel_query.HasBindPose():
        return "its skeleton has no bindTransforms"
    return None


def joint_frames(skel_query, time):
    """Rest transforms in skeleton space and bind transforms, (J, 4, 4) each."""
    rest = _matrices(skel_query.ComputeJointSkelTransforms(time, True))
    bind = _matrices(skel_query.GetJointWorldBindTransforms())
    return rest, bind


def skinning_transforms(skel_query, time):
    """Rest-pose skinning transforms S_j = B_j⁻¹ · R_j (J, 4, 4), skeleton joint order."""
    rest, bind = joint_frames(skel_query, time)
    return np.linalg.inv(bind) @ rest


def _prim_order(skin, transforms):
    """Skeleton-order transforms -> the prim's ``skel:joints`` order, or None with a reason."""
    order = skin.query.GetJointOrder()
    if not order:
        return transforms, None
    skel_order = [str(j) for j in skin.skel_query.GetJointOrder()]
    where = {name: i for i, name in enumerate(skel_order)}
    missing = [str(j) for j in order if str(j) not in where]
    if missing:
        return None, f"skel:joints names joint {missing[0]!r}, which its skeleton lacks"
    return transforms[[where[str(j)] for j in order]], None


def resolve_rest(skin, n, time, skel_to_world):
    """Fill ``skin.lin``/``skin.offset`` for a prim of ``n`` points; returns a reason
    string when it cannot be skinned (indices out of range, bad weights), else None.

    skel_to_world : (4, 4) the skeleton's local-to-world at rest
    """
    transforms, why = _prim_order(skin, skinning_transforms(skin.skel_query, time))
    if why:
        return why
    indices, weights = skin.query.ComputeVaryingJointInfluences(n, time)
    m = skin.query.GetNumInfluencesPerComponent()
    idx = np.array(indices, dtype=np.int64)
    w = np.array(weights, dtype=np.float64)
    if m < 1 or len(idx) != n * m or len(w) != n * m:
        return "joint influences do not match the point count"
    idx, w = idx.reshape(n, m), w.reshape(n, m)
    if len(idx) and (idx.min() < 0 or idx.max() >= len(transforms)):
        return "joint indices outside the skeleton's joints"
    if not np.isfinite(w).all():
        return "joint weights hold NaN or infinity"
    total = w.sum(axis=1, keepdims=True)
    w = np.divide(w, total, out=np.zeros_like(w), where=total != 0)
    blend = np.zeros((n, 4, 4))
    for i in range(m):  # m influences per point: a few (n, 4, 4) accumulations
        blend += w[:, i, None, None] * transforms[idx[:, i]]
    geom_bind = np.array(skin.query.GetGeomBindTransform(time), dtype=np.float64).reshape(4, 4)
    a = geom_bind @ blend @ skel_to_world
    skin.lin, skin.offset = a[:, :3, :3], a[:, 3, :3]
    return None


# ----------------------------------------------------------------------------- skeleton
def rigid_motion(origins, moved, rotations):
    """Row-vector 4×4 world motions (J, 4, 4): x ↦ (x − o)·Rᵀ + o' for each joint."""
    x = np.zeros((len(origins), 4, 4))
    x[:, :3, :3] = np.swapaxes(rotations, 1, 2)
    x[:, 3, :3] = moved - np.einsum("ni,nij->nj", origins, x[:, :3, :3])
    x[:, 3, 3] = 1.0
    return x


def moved_skeleton(rest, bind, parents, world_motion, skel_to_world):
    """New joint-local rest transforms and bind transforms after moving each joint.

    rest, bind : (J, 4, 4) skeleton-space rest and bind transforms
    parents : (J,) parent index, -1 for roots
    world_motion : (J, 4, 4) row-vector rigid world motion at each joint
    returns : (local rest (J, 4, 4), bind (J, 4, 4))
    """
    skel_motion = skel_to_world @ world_motion @ np.linalg.inv(skel_to_world)
    new_rest = rest @ skel_motion
    new_bind = new_rest @ np.linalg.inv(rest) @ bind  # keeps S_j = B_j⁻¹ R_j
    local = new_rest.copy()
    has_parent = parents >= 0
    local[has_parent] = new_rest[has_parent] @ np.linalg.inv(new_rest[parents[has_parent]])
    return local, new_bind
