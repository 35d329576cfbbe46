"""Region-centric edits: the frame, the working crop and the occluding context of a selection.

A small selection on a large asset is optimised in a frame fitted to the selection (and its
target), so the hash grid, the cameras and the renders spend their resolution on the edit.
The optimisation then touches only a crop: the selected faces and `RegionConfig.crop_rings`
rings of kept faces around them (the seam band, the Laplacian and the freeze loss need them).
Everything else becomes the context: exact inside the SDF's render bound, decimated beyond it
(`fast_simplification`, quadric error), rendered without gradients so that it still occludes
the edit and still fills the frame of wide views. The edited crop is merged back into the full
mesh at the end; every vertex outside the crop keeps its input bits and its attribute rows.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from magicclay.errors import OptimizationError
from magicclay.hybrid.config import FRAMINGS, EditConfig
from magicclay.hybrid.normalize import Normalization
from magicclay.mesh.surface import SurfaceMesh, compact_faces, sub_mesh

AUTO, REGION, OBJECT = FRAMINGS
# Below this length the selection's area-weighted mean normal has no direction (a closed or
# saddle-shaped selection): its cameras orbit the whole sphere.
MIN_AXIS_LENGTH = 0.2


@dataclass(frozen=True)
class EditFrame:
    """Where an edit is optimised: x_frame = (x_local − centre) · scale. `axis` (3,) is the
    selection's mean outward normal in the frame for region cameras, None for the whole-object
    orbit; `cropped` says whether the optimisation works on a crop of the mesh."""

    normalization: Normalization
    axis: torch.Tensor | None
    cropped: bool


@dataclass
class ContextMesh:
    """The uneditable rest of the asset in the frame, without attributes: vertices (C, 3),
    faces (G, 3). `fit_faces` (G,) marks its exact faces, which the SDF fit samples."""

    vertices: torch.Tensor
    faces: torch.Tensor
    fit_faces: torch.Tensor

    def to(self, device) -> "ContextMesh":
        return ContextMesh(self.vertices.to(device), self.faces.to(device), self.fit_faces.to(device))


@dataclass
class Crop:
    """The working mesh (a sub-mesh of the input with its attribute rows, frame coordinates)
    and the context; `faces` (F,) marks the input faces that went into the working mesh."""

    working: SurfaceMesh
    context: ContextMesh
    faces: torch.Tensor


def frame_edit(mesh: SurfaceMesh, config: EditConfig, target: torch.Tensor | None = None,
               guidance_framing: str | None = None) -> EditFrame:
    """The frame of an edit of `mesh` (input coordinates). `target` (N, 3) are the points of the
    guidance's target that belong to the region (reference guidance), framed with it.

    region: the bounding sphere of the region's faces (those with an editable vertex) and the target, grown by
    `region.context_margin` of its radius, maps to the normalised radius. object: the whole
    mesh does (the paper's frame). auto: the guidance's own framing when it has one
    (`guidance_framing`: a prior trained on region-framed views) and the selection leaves
    something kept, else region when the grown sphere is smaller than `region.auto_fraction`
    of the whole mesh's bounding sphere."""
    whole = Normalization.fit(mesh.vertices)
    framing = config.region.framing
    # The region's faces, not only its editable vertices: a low-poly asset's selected faces reach
    # far past them (RiggedSimple's 4.6-long side triangles hang off its editable cap, and framed
    # on the cap they left the field's box and collapsed).
    region = mesh.vertices[torch.unique(mesh.faces[~mesh.frozen[mesh.faces].all(dim=1)])]
    points = region if target is None or not len(target) else torch.cat([region, target.to(region)])
    grown = Normalization.fit(points, margin=config.region.context_margin)
    if framing == AUTO and guidance_framing is not None and bool(mesh.frozen.any()):
        framing = guidance_framing
    elif framing == AUTO:
        framing = REGION if whole.scale < config.region.auto_fraction * grown.scale else OBJECT
    if framing == OBJECT:
        return EditFrame(whole, None, cropped=False)
    return EditFrame(grown, region_axis(mesh), cropped=True)


def region_axis(mesh: SurfaceMesh) -> torch.Tensor | None:
    """(3,) unit area-weighted mean normal of the faces with an editable vertex, or None when
    they face every way (see MIN_AXIS_LENGTH)."""
    region = ~mesh.frozen[mesh.faces].all(dim=1)
    corners = mesh.vertices[mesh.faces[region]].double()
    area_normals = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], dim=-1)
    total = area_normals.sum(0)
    mean_length = total.norm() / area_normals.norm(dim=-1).sum().clamp(min=torch.finfo(torch.float64).tiny)
    if mean_length < MIN_AXIS_LENGTH:
        return None
    return (total / total.norm()).to(mesh.vertices.dtype)


def grow_rings(faces: torch.Tensor, seeds: torch.Tensor, rings: int) -> torch.Tensor:
    """(V,) bool: `seeds` (V,) grown by `rings` rings of faces (one O(F) pass per ring)."""
    reached = seeds.clone()
    for _ in range(rings):
        reached[faces[reached[faces].any(dim=1)].reshape(-1)] = True
    return reached


def crop_mesh(mesh: SurfaceMesh, config: EditConfig, moving: torch.Tensor | None = None) -> Crop:
    """Split `mesh` (frame coordinates) into the working crop and the context: the faces within
    `region.crop_rings` of the vertices that can move (`moving` (V,), by default the editable ones)."""
    reach = grow_rings(mesh.faces, ~mesh.frozen if moving is None else moving, config.region.crop_rings)
    in_crop = reach[mesh.faces].all(dim=1)
    working = sub_mesh(mesh, in_crop)
    context = context_mesh(mesh.vertices, mesh.faces[~in_crop], config)
    return Crop(working, context, in_crop)


def context_mesh(vertices: torch.Tensor, faces: torch.Tensor, config: EditConfig) -> ContextMesh:
    """The context faces: exact where any corner lies inside the render bound, the rest
    decimated to at most `region.context_faces` faces."""
    near = (vertices[faces].norm(dim=-1) < config.render.volume_bound_radius).any(dim=1)
    far_vertices, far_faces = decimate(vertices, faces[~near], config.region.context_faces)
    used, exact_faces = compact_faces(faces[near])
    exact_vertices = vertices[used]
    return ContextMesh(
        vertices=torch.cat([exact_vertices, far_vertices]),
        faces=torch.cat([exact_faces, far_faces + len(exact_vertices)]),
        fit_faces=torch.cat([torch.ones(len(exact_faces), dtype=torch.bool, device=faces.device),
                             torch.zeros(len(far_faces), dtype=torch.bool, device=faces.device)]),
    )


def decimate(vertices: torch.Tensor, faces: torch.Tensor, target_faces: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(vertices (C, 3), faces (G, 3)) of the triangles `faces` of `vertices`, compacted and
    quadric-decimated to about `target_faces` when they have more."""
    used, triangles = compact_faces(faces)
    points = vertices[used]
    if len(triangles) <= target_faces:
        return points, triangles
    import fast_simplification

    reduced_points, reduced_faces = fast_simplification.simplify(
        points.detach().cpu().numpy().astype(np.float32), triangles.cpu().numpy().astype(np.int32),
        target_reduction=1.0 - target_faces / len(triangles))
    reduced_faces = reduced_faces[_proper(reduced_points.astype(np.float64), reduced_faces)]
    return (torch.from_numpy(np.ascontiguousarray(reduced_points)).to(vertices),
            torch.from_numpy(reduced_faces.astype(np.int64)).to(faces.device))


def _proper(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(G,) bool: faces with three distinct corners and a non-zero area (decimation can leave
    others, and a face without a plane cannot be shaded)."""
    distinct = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    corners = points[faces]
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return distinct & (area > 0)


def merge_crop(edited: SurfaceMesh, original: SurfaceMesh, crop_faces: torch.Tensor) -> SurfaceMesh:
    """The full mesh (input coordinates): the `edited` crop followed by the input's vertices
    and faces outside the crop (`crop_faces` (F,) over the input), with their attribute rows.
    The crop's border vertices are frozen, so they are the input's and join the two parts."""
    source = edited.vertex_attrs["source_index"]
    outside_faces = original.faces[~crop_faces]
    in_edited = torch.zeros(original.num_vertices, dtype=torch.bool, device=original.device)
    in_edited[source[source >= 0]] = True
    extra = torch.zeros_like(in_edited)
    extra[outside_faces.reshape(-1)] = True
    extra &= ~in_edited
    index = torch.full((original.num_vertices,), -1, dtype=torch.long, device=original.device)
    index[source[source >= 0]] = torch.nonzero(source >= 0).squeeze(1)
    index[extra] = edited.num_vertices + torch.arange(int(extra.sum()), device=original.device)
    return SurfaceMesh(
        vertices=torch.cat([edited.vertices, original.vertices[extra]]),
        faces=torch.cat([edited.faces, index[outside_faces]]),
        frozen=torch.cat([edited.frozen, original.frozen[extra]]),
        vertex_attrs={k: torch.cat([v, original.vertex_attrs[k][extra]]) for k, v in edited.vertex_attrs.items()},
        face_attrs={k: torch.cat([v, original.face_attrs[k][~crop_faces]]) for k, v in edited.face_attrs.items()},
    )


def region_target(target_vertices: torch.Tensor, mesh: SurfaceMesh) -> torch.Tensor:
    """The target points (N, 3) whose nearest input vertex is editable: the part of a reference
    mesh that the selection is meant to become (its kept part coincides with the input)."""
    from scipy.spatial import cKDTree

    points = target_vertices.detach().cpu().double().numpy()
    _, nearest = cKDTree(mesh.vertices.detach().cpu().double().numpy()).query(points)
    editable = ~mesh.frozen.cpu().numpy()[nearest]
    return target_vertices[torch.from_numpy(editable).to(target_vertices.device)]


def crop_target(vertices: torch.Tensor, faces: torch.Tensor, bound: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The target triangles (frame coordinates) with a corner inside the sphere of radius `bound`,
    compacted: what a cropped edit's target renders show over the context."""
    near = (vertices[faces].norm(dim=-1) < bound).any(dim=1)
    used, compacted = compact_faces(faces[near])
    return vertices[used], compacted


@dataclass
class EditPlan:
    """What an edit optimises: the input (`original`, input coordinates), its frame, and the
    working mesh in the frame (the crop, or the whole input when `crop` is None)."""

    original: SurfaceMesh
    frame: EditFrame
    working: SurfaceMesh
    crop: Crop | None

    @property
    def context(self) -> ContextMesh | None:
        return None if self.crop is None else self.crop.context

    def fit_mesh(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(vertices, faces) the SDF is fitted to (the working mesh plus the context's exact
        faces, or the whole input) and the faces of the decimated rest, which only sign it."""
        if self.crop is None:
            return self.working.vertices, self.working.faces, None
        context = self.crop.context
        offset = self.working.num_vertices
        vertices = torch.cat([self.working.vertices, context.vertices])
        faces = torch.cat([self.working.faces, context.faces[context.fit_faces] + offset])
        return vertices, faces, context.faces[~context.fit_faces] + offset

    def merged(self, edited: SurfaceMesh) -> SurfaceMesh:
        """The edited working mesh (input coordinates) as a whole mesh."""
        return edited if self.crop is None else merge_crop(edited, self.original, self.crop.faces)


def plan_edit(original: SurfaceMesh, config: EditConfig, target: torch.Tensor | None = None,
              guidance_framing: str | None = None, moving: torch.Tensor | None = None) -> EditPlan:
    """The plan of an edit of `original` (input coordinates) toward a reference whose vertices
    are `target` (N, 3), input coordinates, when there is one; `guidance_framing` as in frame_edit.
    `moving` (V,) bool marks the vertices that can move where that is more than the editable
    ones (the limit surface of a subdivision cage moves where the cage's stencils reach)."""
    if not (~original.frozen).any():
        raise OptimizationError("the selection leaves no editable vertex (select a larger region)")
    frame = frame_edit(original, config, None if target is None else region_target(target, original), guidance_framing)
    framed = replace(original, vertices=frame.normalization.to_frame(original.vertices))
    if not frame.cropped:
        return EditPlan(original, frame, framed, None)
    crop = crop_mesh(framed, config, moving)
    return EditPlan(original, frame, crop.working, crop)

