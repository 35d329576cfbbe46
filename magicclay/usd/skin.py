"""UsdSkel binding of a mesh as dense tensors, and the skinning check for written layers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Gf, Usd, UsdGeom, UsdSkel

from magicclay.errors import InputError
from magicclay.usd.primvars import STATIC_TIME

JOINT_INDICES = "skel:jointIndices"
JOINT_WEIGHTS = "skel:jointWeights"


@dataclass
class SkinBinding:
    """Linear-blend skinning data of one mesh, per original point.

    joint_indices / joint_weights: (N, k) as authored (a constant binding's one row repeated);
    dense: (N, J) float32 with rows summing to 1; constant: the influences have constant
    interpolation (a rigid binding: every point on the same joints).
    """

    skeleton_path: str | None
    joints: list[str]
    geom_bind_transform: Gf.Matrix4d
    influences: int
    joint_indices: np.ndarray
    joint_weights: np.ndarray
    dense: np.ndarray
    constant: bool = False


def read_skin(mesh: UsdGeom.Mesh, num_points: int) -> SkinBinding | None:
    """The mesh's skinning, or None when it has no joint influences."""
    prim = mesh.GetPrim()
    binding = UsdSkel.BindingAPI(prim)
    indices_pv, weights_pv = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
    if not (indices_pv and indices_pv.HasValue() and weights_pv and weights_pv.HasValue()):
        return None
    k = indices_pv.GetElementSize()
    indices = np.asarray(indices_pv.ComputeFlattened(STATIC_TIME), dtype=np.int64)
    weights = np.asarray(weights_pv.ComputeFlattened(STATIC_TIME), dtype=np.float32)
    where = f"{prim.GetPath()}"
    constant = indices_pv.GetInterpolation() == UsdGeom.Tokens.constant
    if constant:
        indices, weights = np.tile(indices, num_points), np.tile(weights, num_points)
    if indices.size != num_points * k or weights.size != num_points * k:
        raise InputError(f"{where}: skel:jointIndices/jointWeights hold {indices.size}/{weights.size} entries, need {num_points}x{k}")
    skeleton = binding.GetInheritedSkeleton()
    joints = _joint_order(binding, skeleton)
    indices, weights = indices.reshape(num_points, k), weights.reshape(num_points, k)
    if joints and indices.size and (indices.min() < 0 or indices.max() >= len(joints)):
        raise InputError(f"{where}: skel:jointIndices reach {indices.max()} but the skeleton has {len(joints)} joints")
    num_joints = len(joints) if joints else int(indices.max()) + 1
    dense = np.zeros((num_points, num_joints), dtype=np.float32)
    np.add.at(dense, (np.repeat(np.arange(num_points), k), indices.ravel()), weights.ravel())
    totals = dense.sum(axis=1, keepdims=True)
    dense = np.divide(dense, totals, out=np.zeros_like(dense), where=totals > 0)
    return SkinBinding(
        skeleton_path=str(skeleton.GetPath()) if skeleton else None,
        joints=joints,
        geom_bind_transform=binding.GetGeomBindTransformAttr().Get() or Gf.Matrix4d(1.0),
        influences=k,
        joint_indices=indices,
        joint_weights=weights,
        dense=dense,
        constant=constant,
    )


def _joint_order(binding: UsdSkel.BindingAPI, skeleton: UsdSkel.Skeleton) -> list[str]:
    local = binding.GetJointsAttr().Get()
    if local:
        return [str(j) for j in local]
    if skeleton:
        return [str(j) for j in (skeleton.GetJointsAttr().Get() or [])]
    return []


def skinned_points(stage: Usd.Stage, mesh_path: str, times: list[float]) -> list[np.ndarray]:
    """World-independent skinned points (skel space) of `mesh_path` at each time, via UsdSkel.

    Raises ValueError when UsdSkel cannot skin the mesh (stale sizes, missing skeleton).
    """
    prim = stage.GetPrimAtPath(mesh_path)
    skel_root = UsdSkel.Root.Find(prim)
    if not skel_root:
        raise ValueError(f"{mesh_path}: not under a SkelRoot")
    cache = UsdSkel.Cache()
    cache.Populate(skel_root, Usd.TraverseInstanceProxies())
    binding_query = cache.GetSkinningQuery(prim)
    if not binding_query:
        raise ValueError(f"{mesh_path}: no skinning query")
    skeleton = UsdSkel.BindingAPI(prim).GetInheritedSkeleton()
    skel_query = cache.GetSkelQuery(skeleton)
    results = []
    for time in times:
        transforms = skel_query.ComputeSkinningTransforms(time)
        points = UsdGeom.Mesh(prim).GetPointsAttr().Get(time)
        if not binding_query.ComputeSkinnedPoints(transforms, points, time):
            raise ValueError(f"{mesh_path}: ComputeSkinnedPoints failed at time {time}")
        results.append(np.asarray(points, dtype=np.float32).copy())
    return results
