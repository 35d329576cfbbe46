"""Region framing: the frame, the crop and its merge, the context, the cone cameras."""

from __future__ import annotations

import math

import numpy as np

import pytest
import torch

from magicclay.errors import InputError
from magicclay.hybrid.config import apply_overrides, build_config, load_config
from magicclay.hybrid.loop import run
from magicclay.hybrid.region import ContextMesh, crop_mesh, decimate, frame_edit, grow_rings, merge_crop, plan_edit, region_axis
from magicclay.hybrid.renders import CONTEXT_SHOWN, depth_composite, render_context, with_coverage_depth
from magicclay.mesh.weld import edge_statistics
from magicclay.render.camera import CameraRanges, orbit_cameras, sample_cone_cameras
from magicclay.render.mesh_renderer import render_mesh
from tests.hybrid.helpers import cap_input, tiny_config


def small_cap():
    """An icosphere of 5,120 faces with a small cap around +Y selected (about 0.17 of the
    sphere's radius, so `auto` frames it)."""
    return cap_input(subdivisions=4, cap=0.493)


def test_auto_frames_a_small_selection_and_not_a_large_one():
    config = tiny_config()
    small, large = small_cap().surface_mesh(), cap_input().surface_mesh()
    region = frame_edit(small, config)
    assert region.cropped and region.axis is not None
    assert torch.allclose(region.axis, torch.tensor([0.0, 1.0, 0.0]), atol=1e-3)
    region_faces = small.faces[~small.fully_frozen_faces()]
    framed = region.normalization.to_frame(small.vertices[torch.unique(region_faces)])
    margin = config.region.context_margin
    assert framed.norm(dim=1).max() == pytest.approx(0.7 / (1 + margin), rel=1e-4)
    assert not frame_edit(large, config).cropped
    assert frame_edit(large, apply_overrides(config, {"region": {"framing": "region"}})).cropped
    assert not frame_edit(small, apply_overrides(config, {"region": {"framing": "object"}})).cropped


def test_auto_takes_the_guidance_framing_unless_told_otherwise():
    """A prior trained on region-framed views frames even a large selection; an explicit
    framing wins; a selection of everything stays on the whole object."""
    config, large = tiny_config(), cap_input().surface_mesh()
    assert frame_edit(large, config, guidance_framing="region").cropped
    assert not frame_edit(large, apply_overrides(config, {"region": {"framing": "object"}}), guidance_framing="region").cropped
    everything = cap_input(cap=-1.0).surface_mesh()
    everything.frozen[:] = False
    assert not frame_edit(everything, config, guidance_framing="region").cropped


def test_the_bundled_prior_names_the_framing_it_was_trained_in(tmp_path):
    from magicclay.recipes import sds
    from magicclay.guidance.shape_prior import bundled_prior, trained_framing

    assert sds(None, "a horn on top").framing == trained_framing(bundled_prior())
    assert trained_framing(tmp_path) is None


def test_a_closed_selection_has_no_axis():
    everything = cap_input(cap=-1.0).surface_mesh()
    everything.frozen[:] = False
    assert region_axis(everything) is None


def test_crop_holds_the_selection_and_rings_and_merges_back_exactly():
    mesh = small_cap().surface_mesh()
    config = tiny_config()
    crop = crop_mesh(mesh, config)
    reach = grow_rings(mesh.faces, ~mesh.frozen, config.region.crop_rings)
    assert torch.equal(crop.faces, reach[mesh.faces].all(dim=1))
    assert crop.working.num_faces < mesh.num_faces / 4
    assert int((~crop.working.frozen).sum()) == int((~mesh.frozen).sum())
    border = torch.zeros(mesh.num_vertices, dtype=torch.bool)
    border[mesh.faces[crop.faces].reshape(-1)] = True
    outside = torch.zeros_like(border)
    outside[mesh.faces[~crop.faces].reshape(-1)] = True
    assert mesh.frozen[border & outside].all()
    merged = merge_crop(crop.working, mesh, crop.faces)
    source = merged.vertex_attrs["source_index"]
    assert torch.equal(torch.sort(source).values, torch.arange(mesh.num_vertices))
    assert torch.equal(merged.vertices, mesh.vertices[source])
    assert torch.equal(merged.frozen, mesh.frozen[source])
    assert torch.equal(torch.sort(merged.face_attrs["source_triangle"]).values, torch.arange(mesh.num_faces))
    assert torch.equal(source[merged.faces], mesh.faces[merged.face_attrs["source_triangle"]])


def test_context_is_exact_inside_the_bound_and_decimated_beyond():
    mesh = cap_input(subdivisions=4).surface_mesh()
    mesh.vertices *= 4.0  # most of the sphere lies outside the render bound (radius 1)
    config = tiny_config(region={"context_faces": 500})
    context = crop_mesh(mesh, config).context
    assert len(context.faces) < mesh.num_faces
    assert int((~context.fit_faces).sum()) <= 500
    exact = context.vertices[context.faces[context.fit_faces]]
    assert (exact.norm(dim=-1) < 1.0).any(dim=1).all()
    vertices, faces = decimate(mesh.vertices, mesh.faces, 300)
    assert len(faces) <= 300 and int(faces.max()) < len(vertices)
    assert edge_statistics(faces)["non_manifold_edges"] == 0


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_cone_cameras_look_at_the_origin_from_inside_the_cone(up_axis):
    axis = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, 0.9]), dim=0)
    generator = torch.Generator().manual_seed(3)
    ranges = CameraRanges(distance=(2.0, 2.5))
    cameras = sample_cone_cameras(64, generator, axis, 40.0, ranges, wide_fraction=0.25, wide_zoom=3.0, up_axis=up_axis)
    eyes = cameras.eye
    angles = torch.rad2deg(torch.acos((torch.nn.functional.normalize(eyes, dim=1) @ axis).clamp(-1, 1)))
    assert angles.max() <= 40.0 + 1e-3
    wide = cameras.distance > 2.5 + 1e-6
    assert 0 < int(wide.sum()) < 64 and (cameras.distance[wide] >= 6.0 - 1e-5).all()
    # The optical axis (-Z in camera space) points from the eye to the origin.
    forward = -cameras.world_to_cam[:, 2, :3]
    assert torch.allclose(forward, -torch.nn.functional.normalize(eyes, dim=1), atol=1e-5)


def test_context_in_front_hides_the_mesh_behind_it():
    near_quad = torch.tensor([[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [1.0, 1.0, 0.5], [-1.0, 1.0, 0.5]])
    far_quad = near_quad.clone()
    far_quad[:, 2] = -0.5
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    cameras = orbit_cameras(0.0, 0.0, 3.0, math.radians(20.0))
    mesh = with_coverage_depth(render_mesh(far_quad, faces, cameras, 16, color_fn=lambda p: torch.ones_like(p)))

    context = render_context(ContextMesh(near_quad * torch.tensor([0.3, 0.3, 1.0]), faces, torch.ones(2, dtype=torch.bool)),
                             cameras, 16)
    both = depth_composite(mesh, context)
    hidden = context["face_id"] >= 0
    assert hidden.any() and (mesh["face_id"][hidden] >= 0).all()
    assert (both["face_id"][hidden] == -1).all()
    assert torch.equal(both[CONTEXT_SHOWN], hidden)
    assert torch.allclose(both["rgb"][hidden], context["rgb"][hidden])
    assert torch.allclose(both["rgb"][~hidden], mesh["rgb"][~hidden])


def test_a_cropped_run_keeps_every_vertex_outside_the_edit_bit_for_bit():
    from magicclay.guidance.target_renders import ReferenceGuidance
    from magicclay.hybrid.renders import mesh_target_fn

    edit_input = small_cap()
    config = tiny_config(region={"framing": "region"})
    original = edit_input.surface_mesh()
    plan = plan_edit(original, config)
    assert plan.crop is not None and plan.working.num_faces < original.num_faces
    target = plan.frame.normalization.to_frame(original.vertices) * 1.05
    guidance = ReferenceGuidance(mesh_target_fn(target, original.faces, plan.context), weights={"opacity": 1.0, "normal": 1.0})
    result = run(edit_input, guidance, config, plan=plan)
    mesh = result.mesh
    assert result.stats["framing"] == "region"
    source = mesh.vertex_attrs["source_index"]
    kept = mesh.frozen & (source >= 0)
    assert int(kept.sum()) == int(original.frozen.sum())
    assert torch.equal(mesh.vertices[kept], original.vertices[source[kept]])
    assert edge_statistics(mesh.faces)["non_manifold_edges"] == 0
    outside = (~plan.crop.faces).nonzero().squeeze(1)
    assert set(outside.tolist()) <= set(mesh.face_attrs["source_triangle"].tolist())


def test_bad_region_settings_are_refused(tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text('[region]\nframing = "closeup"\n')
    with pytest.raises(InputError, match="region.framing 'closeup'"):
        load_config(config)
    config.write_text("[region]\ncrop_rings = 0\n")
    with pytest.raises(InputError, match="crop_rings"):
        build_config(config, 0, "cpu", None, None)


def test_a_region_framed_edit_of_a_skinned_textured_asset_writes_a_valid_layer(tmp_path):
    """CesiumMan (skinned, textured): a small patch of the torso edited in a region frame. The
    merged crop carries every primvar and skin weight into a layer that validates (exit 0)."""
    import json
    import shutil

    import numpy as np
    from pxr import Usd, UsdGeom

    from magicclay.cli import main
    from tests.conftest import shared_data
    from tests.hybrid.helpers import TINY_SETTINGS, settings_toml
    from tests.usd.helpers import CESIUM_MAN

    asset = tmp_path / "CesiumMan.usdz"
    shutil.copyfile(shared_data(*CESIUM_MAN), asset)
    source = Usd.Stage.Open(str(asset))
    shot = tmp_path / "shot.usda"
    shot.write_text(f'#usda 1.0\n(\n    defaultPrim = "{source.GetDefaultPrim().GetName()}"\n'
                    f'    metersPerUnit = {source.GetMetadata("metersPerUnit")}\n    upAxis = "{source.GetMetadata("upAxis")}"\n'
                    f'    subLayers = [@./{asset.name}@]\n)\n')
    settings, report = tmp_path / "tiny.toml", tmp_path / "report.json"
    settings.write_text(settings_toml({**TINY_SETTINGS, "region": {"framing": "region"}}))
    assert main(["select", str(shot), "--sphere", "0,0,1,0.12"]) == 0
    assert main(["edit", str(shot), "--reference", str(asset), "--config", str(settings), "--no-quality-gate",
                 "--json", str(report)]) == 0
    result = json.loads(report.read_text())
    assert result["framing"] == "region" and result["working_faces"] < result["faces_before"] / 4
    assert result["frozen_max_abs_change"] == 0.0
    composed = Usd.Stage.Open(result["root_layer"])
    mesh = UsdGeom.Mesh(composed.GetPrimAtPath(result["prim"]))
    weights = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("skel:jointWeights").Get()).reshape(len(mesh.GetPointsAttr().Get()), -1)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)


def test_a_context_pixel_that_cannot_be_shaded_is_left_empty(monkeypatch):
    """One non-finite normal in the context's render once turned every render it is composited
    into to NaN (a 1.5M-face asset's context, iteration 594): such pixels are dropped instead."""
    import magicclay.hybrid.renders as renders

    quad = torch.tensor([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    context = ContextMesh(quad, torch.tensor([[0, 1, 2], [0, 2, 3]]), torch.ones(2, dtype=torch.bool))
    cameras = orbit_cameras(0.0, 0.0, 3.0, math.radians(40.0))
    real = renders.render_mesh

    def one_broken_pixel(*args, **kwargs):
        images = real(*args, **kwargs)
        images["normal"][0, 8, 8] = float("nan")
        return images

    monkeypatch.setattr(renders, "render_mesh", one_broken_pixel)
    images = render_context(context, cameras, 16)
    assert all(torch.isfinite(images[k]).all() for k in ("rgb", "normal", "opacity", "depth"))
    assert images["face_id"][0, 8, 8] == -1 and images["opacity"][0, 8, 8] == 0
    assert (images["face_id"] >= 0).sum() > 100


def test_decimation_drops_faces_without_a_plane():
    from magicclay.hybrid.region import _proper

    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 0, 2], [0, 1, 3]])
    assert _proper(points, faces).tolist() == [True, False, False]
