"""Do a prior's per-view answers make a shape? The demo's Spot-head edit fitted to fixed target
views instead of to a prior's score: a fixed set of the region-framed edit's own cameras, each with
a target picture in the prior's image format (camera-space normals and opacity, 32²), pulled by
an L2 term on the pixels the guidance mask leaves free, both SDF renders, as SDS pulls them.

The targets are either what SDS on the pixels makes of Spot's views under a prompt
(`--targets prior`, denoised_views.pixel_sds: each view's own answer, kept pixels held) or the
demo's concept horn seen through the same cameras (`--targets concept`, one shape seen N times,
the control). Where the control grows its horn and the prior's answers grow nothing, the answers
do not agree on one shape, and no setting of the 3D optimisation can make one out of them.

The cameras are the region-framed edit's cone about the selection's mean normal, or with
`--selection-up LOW HIGH` an orbit stood on that normal (the normal up in every view) at
elevations LOW..HIGH degrees from the plane across it: the selection is then the top of every view.

    python pipelines/prior/fit_views.py --model magicclay/data/shape_prior --targets prior \\
        --prompt "a horn on top" --views 24 --out fit.png [--iterations 200] [--pixel-steps 300] \\
        [--selection-up -10 20]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import trimesh

from denoised_views import kept_share, pixel_sds, spot_head
from samples import picture
from train import IMAGE_SIZE, framed_views, region_frame, region_views

from magicclay.demo import DEMO_RESOLUTION, build_demo_stage, head_change, spot_with_horn
from magicclay.guidance.protocol import GUIDANCE_MASK, GuidanceOutput
from magicclay.guidance.score_distillation import load_diffusion_model, normal_images, sds_target_loss
from magicclay.settings import LOW_RES_SDF
from magicclay.hybrid.config import CameraConfig, apply_overrides, build_config
from magicclay.hybrid.losses import downsample
from magicclay.hybrid.loop import run
from magicclay.preview import write_png
from magicclay.render.camera import CameraRanges, Cameras, orbit_cameras, sample_cameras
from magicclay.usd.read import read_edit_input

CELL = 64
# SDS's settings under which the bundled prior's pixel answers grow a horn (docs/experiments.md).
PIXEL_GUIDANCE_SCALE = 20.0
PIXEL_MAX_STEP = 0.8


@dataclass
class Renewal:
    """How ViewTargets renews a view's target (an iterative dataset update): once `every`
    iterations have passed since its last one, from the view's current picture, by `steps` steps
    of SDS on its pixels under `prompt`, `held` (N, 1, 32, 32) of each pixel kept."""

    model: object
    prompt: str
    held: torch.Tensor
    every: int
    steps: int
    seed: int


@dataclass
class ViewTargets:
    """Guidance toward `targets` (N, 4, 32, 32), one per camera of a fixed set: the renders of
    camera `index[i]` are pulled by (x0 − target)·mask, x0 the prior's picture of them, as the
    SDS term pulls by its gradient. `index` is set by the camera function before each step.
    With a `renewal`, targets are renewed from the renders as the fit goes."""

    targets: torch.Tensor
    renewal: Renewal | None = None
    index: torch.Tensor | None = None
    name: str = "view_targets"
    resolution_hint: int = IMAGE_SIZE

    def __post_init__(self):
        self.renewed = torch.zeros(len(self.targets), dtype=torch.long)

    def loss(self, renders: dict[str, torch.Tensor], cameras: Cameras, step: int) -> GuidanceOutput:
        x0 = normal_images(renders, cameras, IMAGE_SIZE)
        if self.renewal is not None:
            self._renew(x0.detach(), cameras, step)
        gradient = x0.detach() - self.targets[self.index].to(x0)
        if GUIDANCE_MASK in renders:
            gradient = gradient * downsample(renders[GUIDANCE_MASK].to(gradient), IMAGE_SIZE).permute(0, 3, 1, 2)
        loss = sds_target_loss(x0, gradient)
        return GuidanceOutput(loss=loss, terms={"view_targets": float(loss.detach())})

    def _renew(self, pictures: torch.Tensor, cameras: Cameras, step: int) -> None:
        r = self.renewal
        due = step - self.renewed[self.index] >= r.every
        if not bool(due.any()):
            return
        views = self.index[due]
        self.targets[views] = pixel_sds(r.model, r.prompt, pictures[due], cameras[due], r.held[views], r.steps,
                                        PIXEL_GUIDANCE_SCALE, PIXEL_MAX_STEP, r.seed + step)
        self.renewed[views] = step

    def describe(self) -> dict:
        return {"name": self.name, "views": len(self.targets)}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


def cycled(cameras: Cameras, guidance: ViewTargets, batch: int):
    """The camera function that shows `cameras` `batch` at a time, in turn, and tells `guidance` which."""

    def camera_fn(iteration: int, generator: torch.Generator) -> Cameras:
        guidance.index = (torch.arange(batch) + batch * iteration) % len(cameras)
        return cameras[guidance.index]

    return camera_fn


def rotation_taking_y_to(axis: torch.Tensor) -> torch.Tensor:
    """(3, 3) the rotation about Y × `axis` that takes +Y onto the unit `axis` (3,)."""
    up = torch.tensor([0.0, 1.0, 0.0])
    cosine = float(up @ axis)
    if cosine < -1.0 + 1e-6:
        return torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    v = torch.linalg.cross(up, axis)
    cross = torch.tensor([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return torch.eye(3) + cross + cross @ cross / (1.0 + cosine)


def selection_up_cameras(frame, c: CameraConfig, views: int, elevation_deg: tuple[float, float],
                         generator: torch.Generator) -> Cameras:
    """`views` cameras at the distances and fovs of the rig `c` (a share of them zoomed out to the
    context, as its cone's are), on an orbit stood on the selection's mean normal in the edit
    frame `frame`."""
    orbit = sample_cameras(views, generator, CameraRanges(distance=c.distance, fov_y_deg=c.fov_deg, elevation_deg=elevation_deg))
    wide = torch.rand(views, generator=generator) < c.wide_fraction
    orbit = orbit_cameras(orbit.elevation, orbit.azimuth, torch.where(wide, orbit.distance * c.wide_zoom, orbit.distance), orbit.fov_y)
    turn = rotation_taking_y_to(frame.axis.float())
    # An orbit's eyes look at the origin, so turning the world about it keeps each view's translation.
    world_to_cam = orbit.world_to_cam.clone()
    world_to_cam[:, :3, :3] = orbit.world_to_cam[:, :3, :3] @ turn.T
    return replace(orbit, world_to_cam=world_to_cam, eye=orbit.eye @ turn.T)


def targets_for(kind: str, views: int, model: Path | None, prompt: str, pixel_steps: int, seed: int,
                selection_up: tuple[float, float] | None = None):
    """(Spot's views, the targets, the cameras, (the prior, the held share of each pixel) or None
    for the concept), each view (N, 4, 32, 32)."""
    before = spot_head()
    scenes = [(before.vertices.numpy(), before.faces.numpy()), spot_with_horn()]
    generator = torch.Generator().manual_seed(seed)
    if selection_up is None:
        (spot, horn), cameras = region_views(before, scenes, views, generator)
    else:
        config, frame = region_frame(before)
        cameras = selection_up_cameras(frame, config.cameras, views, selection_up, generator)
        spot, horn = framed_views(frame, scenes, cameras)
    if kind == "concept":
        return spot, horn, cameras, None
    prior = load_diffusion_model(model, "cpu", LOW_RES_SDF)
    held = kept_share(before, cameras)
    answers = pixel_sds(prior, prompt, spot, cameras, held, pixel_steps, PIXEL_GUIDANCE_SCALE, PIXEL_MAX_STEP, seed)
    return spot, answers, cameras, (prior, held)


def fit(targets: torch.Tensor, cameras: Cameras, iterations: int, seed: int, renewal: Renewal | None = None):
    """(head_change figures, the fitted mesh's pictures through `cameras`, the fitted mesh (Spot's
    local space), the targets at the end) of the demo's head edit fitted to `targets` (renewed by
    `renewal` when given), region-framed, draft settings."""
    config = build_config(None, seed=seed, device="cpu", iterations=iterations, resolution=DEMO_RESOLUTION,
                          quality_gate=False, preset="draft")
    config = apply_overrides(config, {"region": {"framing": "region"}})
    guidance = ViewTargets(targets.clone(), renewal)
    with tempfile.TemporaryDirectory() as folder:
        stage, prim, _ = build_demo_stage(Path(folder))
        edit_input = read_edit_input(stage, prim)
    result = run(edit_input, guidance, config, camera_fn=cycled(cameras, guidance, config.render.batch))
    mesh = result.mesh
    vertices = mesh.vertices.detach()
    _, frame = region_frame(spot_head())
    (pictures,) = framed_views(frame, [(vertices, mesh.faces)], cameras)
    return head_change(vertices.numpy(), mesh.faces.numpy()), pictures, mesh, guidance.targets


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", choices=["prior", "concept"], required=True)
    parser.add_argument("--model", type=Path, help="the prior folder (--targets prior)")
    parser.add_argument("--prompt", default="a horn on top")
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--pixel-steps", type=int, default=300)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--selection-up", type=float, nargs=2, metavar=("LOW", "HIGH"),
                        help="an orbit stood on the selection's mean normal, at these elevations (degrees)")
    parser.add_argument("--out", type=Path, required=True,
                        help="picture: Spot's views, the targets (first and, renewed, last), the fitted mesh")
    parser.add_argument("--mesh", type=Path, help="also write the fitted mesh here (OBJ, Spot's local space)")
    parser.add_argument("--renew-every", type=int, metavar="N",
                        help="renew a view's target from its current picture every N iterations (--targets prior)")
    parser.add_argument("--renew-steps", type=int, default=100, help="pixel SDS steps of a renewal")
    args = parser.parse_args(argv)
    if args.targets == "prior" and args.model is None:
        parser.error("--targets prior needs --model")
    if args.renew_every is not None and args.targets != "prior":
        parser.error("--renew-every needs --targets prior")
    spot, targets, cameras, prior = targets_for(args.targets, args.views, args.model, args.prompt, args.pixel_steps,
                                                args.seed, None if args.selection_up is None else tuple(args.selection_up))
    renewal = None
    if args.renew_every is not None:
        model, held = prior
        renewal = Renewal(model, args.prompt, held, args.renew_every, args.renew_steps, args.seed)
    figures, fitted, mesh, renewed = fit(targets, cameras, args.iterations, args.seed, renewal)
    if args.mesh is not None:
        trimesh.Trimesh(mesh.vertices.detach().numpy(), mesh.faces.numpy(), process=False).export(str(args.mesh))
    shown = min(args.views, 12)
    rows = [spot, targets] + ([renewed] if renewal is not None else []) + [fitted]
    write_png(args.out, picture([row[:shown] for row in rows], CELL))
    print(json.dumps({"targets": args.targets, "views": args.views, "selection_up": args.selection_up,
                      "renew_every": args.renew_every, **figures}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
