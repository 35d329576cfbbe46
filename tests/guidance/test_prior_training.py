"""The shape prior's training script (pipelines/prior), CI-sized: its data is seeded, a region
scene keeps the part inside its region, and a short run from the bundled folder writes a folder
the ordinary loader reads, whose record names the framing its region scenes were seen in. The
pictures of what a prior learnt: samples from noise, SDEdit from an edit's own views, and SDS on
their pixels with the kept pixels held."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

from magicclay.guidance.score_distillation import load_diffusion_model
from magicclay.settings import LOW_RES_SDF
from magicclay.guidance.shape_prior import bundled_prior, trained_framing
from tests.conftest import REPO_ROOT

PRIOR_SCRIPTS = REPO_ROOT / "pipelines" / "prior"


@pytest.fixture(scope="module")
def prior_modules():
    sys.path.insert(0, str(PRIOR_SCRIPTS))
    try:
        import regions
        import samples
        import train

        yield regions, train, samples
    finally:
        sys.path.remove(str(PRIOR_SCRIPTS))


def test_region_data_is_seeded(prior_modules):
    _, train, _ = prior_modules
    first, labels, views = train.render_region_dataset(3, 2, seed=7)
    again, labels_again, views_again = train.render_region_dataset(3, 2, seed=7)
    assert torch.equal(first, again) and labels == labels_again and torch.equal(views, views_again)
    assert first.shape == (6, 4, train.IMAGE_SIZE, train.IMAGE_SIZE) and all(base is None for base, _ in labels)


def test_a_region_scene_changes_the_host_only_inside_its_region(prior_modules):
    regions, _, _ = prior_modules
    rng = np.random.default_rng(3)
    for _ in range(12):
        scene, before, inside, part = regions.random_region_scene(rng)
        assert inside.any() and not inside.all()
        kept = scene.vertices[: len(before.vertices)][~inside]
        assert np.allclose(kept, before.vertices[~inside]), f"{part} moved the host outside its region"
        assert part is None or part in regions.REGION_PARTS


def test_a_short_run_from_the_bundled_prior_writes_a_loadable_region_framed_folder(tmp_path):
    out = tmp_path / "prior"
    done = subprocess.run([sys.executable, str(PRIOR_SCRIPTS / "train.py"), "--out", str(out), "--shapes", "2",
                           "--region-scenes", "2", "--views", "2", "--steps", "2", "--batch", "4",
                           "--init", str(bundled_prior())], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads((out / "prior.json").read_text())
    assert record["init"]["steps"] == json.loads((bundled_prior() / "prior.json").read_text())["steps"]
    assert trained_framing(out) == "region" and trained_framing(bundled_prior()) is None
    assert load_diffusion_model(out, "cpu", LOW_RES_SDF).backbone == "shape_prior"


def test_sdedit_keeps_more_of_its_start_the_less_it_noises(prior_modules):
    _, _, samples = prior_modules
    model = load_diffusion_model(bundled_prior(), "cpu", LOW_RES_SDF)
    start = torch.zeros(2, 4, 32, 32)
    start[:, 3] = -1.0
    start[:, :, 8:24, 8:24] = torch.tensor([0.0, 0.0, 1.0, 1.0]).view(4, 1, 1)  # a square facing the eye

    def change(strength):
        out = samples.sample(model, "a horn on top", 2, torch.Generator().manual_seed(0), start=start, strength=strength)
        return float((out - start).abs().mean())

    light, heavy = change(0.05), change(0.8)
    assert light < 0.05 < heavy, (light, heavy)


@pytest.mark.parametrize("mode, rows", [([], 3), (["--pixel-sds", "1"], 4)])
def test_the_denoised_views_picture_of_spot_head(tmp_path, mode, rows):
    out = tmp_path / "denoised.png"
    done = subprocess.run([sys.executable, str(PRIOR_SCRIPTS / "denoised_views.py"), "--model", str(bundled_prior()),
                           "--out", str(out), "--prompts", "a horn on top", "--strengths", "0.5", *mode],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    from magicclay.usd.images import read_texels

    image, _ = read_texels(out)
    # The views, the concept horn, (the held pixels,) one prompt's row.
    assert image.shape[:2] == (rows * 128, 6 * 128)


def test_pixel_sds_moves_only_the_pixels_it_may(prior_modules):
    sys.path.insert(0, str(PRIOR_SCRIPTS))
    try:
        import denoised_views
    finally:
        sys.path.remove(str(PRIOR_SCRIPTS))
    before = denoised_views.spot_head()
    spot, _, cameras = denoised_views.head_views(before, seed=0)
    held = denoised_views.kept_share(before, cameras)
    # The kept body shows in every view and the selected face in the close ones.
    assert float(held.amin()) == 0.0 and float(held.amax()) == 1.0
    assert bool((held.flatten(1).amax(dim=1) == 1.0).all())
    model = load_diffusion_model(bundled_prior(), "cpu", LOW_RES_SDF)
    after = denoised_views.pixel_sds(model, "a horn on top", spot, cameras, held, 3, 20.0, 0.8, seed=0)
    fully_held = (held == 1.0).expand_as(spot)
    assert torch.equal(after[fully_held], spot[fully_held])
    assert float((after - spot)[~fully_held].abs().amax()) > 0.0
    again = denoised_views.pixel_sds(model, "a horn on top", spot, cameras, held, 3, 20.0, 0.8, seed=0)
    assert torch.equal(after, again)


def test_the_pictures_see_spot_as_the_demo_edit_does(tmp_path):
    """The head selection of the pictures is the demo stage's, frozen by the edit's rule (every
    vertex of a kept face), so their frame and kept pixels are the edit's; freeing the selection's
    border vertices too made the frame 10% smaller in scale."""
    from magicclay.demo import build_demo_stage
    from magicclay.usd.read import read_edit_input

    sys.path.insert(0, str(PRIOR_SCRIPTS))
    try:
        import denoised_views
    finally:
        sys.path.remove(str(PRIOR_SCRIPTS))
    stage, prim, _ = build_demo_stage(tmp_path)
    edited = read_edit_input(stage, prim).surface_mesh()
    pictured = denoised_views.spot_head()
    assert torch.equal(pictured.faces, edited.faces) and torch.equal(pictured.vertices, edited.vertices)
    assert torch.equal(pictured.frozen, edited.frozen)


def _fit_views():
    sys.path.insert(0, str(PRIOR_SCRIPTS))
    try:
        import fit_views
    finally:
        sys.path.remove(str(PRIOR_SCRIPTS))
    return fit_views


def test_view_targets_pull_only_free_pixels_toward_their_own_camera_target():
    from magicclay.guidance.protocol import GUIDANCE_MASK
    from magicclay.render.camera import orbit_cameras

    fit_views = _fit_views()
    cameras = orbit_cameras(torch.tensor([10.0, 20.0, 30.0]), torch.tensor([0.0, 90.0, 180.0]), 2.5, torch.tensor([0.8] * 3))
    generator = torch.Generator().manual_seed(0)
    normal = torch.nn.functional.normalize(torch.randn(2, 32, 32, 3, generator=generator), dim=-1).requires_grad_()
    opacity = torch.rand(2, 32, 32, 1, generator=generator).requires_grad_()
    mask = torch.ones(2, 32, 32, 1)
    mask[:, :16] = 0.0
    guidance = fit_views.ViewTargets(torch.rand(3, 4, 32, 32, generator=generator) * 2 - 1)
    camera_fn = fit_views.cycled(cameras, guidance, 2)
    shown = camera_fn(1, generator)
    assert guidance.index.tolist() == [2, 0] and torch.equal(shown.eye, cameras.eye[[2, 0]])
    renders = {"normal": normal, "opacity": opacity, GUIDANCE_MASK: mask}
    guidance.loss(renders, shown, 0).loss.backward()
    assert float(opacity.grad[:, :16].abs().max()) == 0.0 and float(opacity.grad[:, 16:].abs().max()) > 0.0
    from magicclay.guidance.score_distillation import normal_images

    guidance.targets[guidance.index] = normal_images(renders, shown, 32).detach()
    assert float(guidance.loss(renders, shown, 0).loss.detach()) == 0.0


def test_a_renewal_renews_only_the_views_shown_and_only_when_due():
    from magicclay.render.camera import orbit_cameras

    fit_views = _fit_views()
    cameras = orbit_cameras(torch.tensor([10.0, 20.0, 30.0]), torch.tensor([0.0, 90.0, 180.0]), 2.5, torch.tensor([0.8] * 3))
    generator = torch.Generator().manual_seed(0)
    renders = {"normal": torch.nn.functional.normalize(torch.randn(2, 32, 32, 3, generator=generator), dim=-1),
               "opacity": torch.rand(2, 32, 32, 1, generator=generator)}
    model = load_diffusion_model(bundled_prior(), "cpu", LOW_RES_SDF)
    renewal = fit_views.Renewal(model, "a horn on top", torch.zeros(3, 1, 32, 32), every=10, steps=1, seed=0)
    start = torch.rand(3, 4, 32, 32, generator=generator) * 2 - 1
    guidance = fit_views.ViewTargets(start.clone(), renewal)
    shown = fit_views.cycled(cameras, guidance, 2)(1, generator)  # views 2 and 0
    guidance.loss(renders, shown, 5)
    assert torch.equal(guidance.targets, start)  # not due before 10 iterations
    guidance.loss(renders, shown, 10)
    assert guidance.renewed.tolist() == [10, 0, 10]
    assert torch.equal(guidance.targets[1], start[1])
    assert not torch.equal(guidance.targets[0], start[0]) and not torch.equal(guidance.targets[2], start[2])


def test_fit_views_fits_the_head_edit_to_the_concept_views(tmp_path):
    out = tmp_path / "fit.png"
    done = subprocess.run([sys.executable, str(PRIOR_SCRIPTS / "fit_views.py"), "--targets", "concept", "--views", "2",
                           "--iterations", "42", "--out", str(out), "--mesh", str(tmp_path / "fit.obj")], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    row = json.loads(done.stdout.strip().splitlines()[-1])
    assert row["targets"] == "concept" and row["max_outward_ratio"] >= 0.0
    assert len(trimesh.load(tmp_path / "fit.obj", process=False).faces) > 0
    from magicclay.usd.images import read_texels

    image, _ = read_texels(out)
    assert image.shape[:2] == (3 * 64, 2 * 64)


def test_selection_up_cameras_put_the_selection_normal_up_in_every_view():
    fit_views = _fit_views()
    config, frame = fit_views.region_frame(fit_views.spot_head())
    cameras = fit_views.selection_up_cameras(frame, config.cameras, 8, (-10.0, 20.0), torch.Generator().manual_seed(0))
    in_view = cameras.world_to_cam[:, :3, :3] @ frame.axis.float()
    assert float(in_view[:, 0].abs().max()) < 1e-5 and bool((in_view[:, 1] > 0.9).all())
    # The eyes still look at the frame's centre from the distances of the edit's rig.
    centre = (cameras.world_to_cam @ torch.tensor([0.0, 0.0, 0.0, 1.0]))[:, :3]
    assert float(centre[:, :2].abs().max()) < 1e-5
    assert torch.allclose(cameras.eye.norm(dim=1), cameras.distance)
