"""Guidance as `magicclay.edit` takes it: the recipe protocol, the built-in recipes (`reference`,
`sds`), ready guidance objects, and backends a studio registers under the `magicclay.guidance`
entry points.

A recipe turns a file or a prompt and the planned edit into the loop's guidance, so it lives above
both: it reads reference meshes through `magicclay.usd` and crops them with `magicclay.hybrid`,
while `magicclay.guidance` sees only renders and cameras. It is built only once the edit is planned
(a reference is drawn in the edit's frame and cropped with it; a diffusion model is loaded on the
run's device), so the planning and rendering code it needs is imported when it builds.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Protocol, runtime_checkable

import numpy as np

from magicclay.errors import InputError
from magicclay.guidance.protocol import Guidance, distinct_guidances

if TYPE_CHECKING:
    import torch

    from magicclay.hybrid.config import EditConfig
    from magicclay.hybrid.region import EditPlan
    from magicclay.usd.read import EditInput

ENTRY_POINT_GROUP = "magicclay.guidance"
# The reference's image loss: normals and silhouettes (colour is the appearance field's own business).
REFERENCE_WEIGHTS = {"normal": 1.0, "opacity": 1.0}


@dataclass(frozen=True)
class GuidanceSetup:
    """What a recipe builds its guidance for: the planned edit (`plan.frame.normalization` maps
    the prim's local space into the frame the renders see; `plan.context` is the kept geometry
    around a cropped edit), the run's device and settings (`config.seed`, `config.sds_low`, ...),
    and the input (None for `generate`'s primitive)."""

    plan: EditPlan
    device: torch.device
    config: EditConfig
    edit_input: EditInput | None


@runtime_checkable
class GuidanceRecipe(Protocol):
    """What `magicclay.edit` takes: a description of the guidance that can build it for a planned edit.

    `describe()` is JSON-serialisable; it goes into the edit's provenance and keys its checkpoint.
    `target_points(edit_input)` returns the (N, 3) points of the prim-local target shape that
    should take part in framing the edit (world space when `edit_input` is None), or None.
    `build(setup)` loads what it needs and returns the loop's guidance. Optionally, a `framing`
    attribute ("region" or "object") is the framing an `auto` edit takes with this guidance
    (the bundled shape prior was trained on region-framed views); without one, `auto` decides
    by the selection's size.
    """

    name: str

    def describe(self) -> dict[str, Any]: ...

    def target_points(self, edit_input: EditInput | None) -> np.ndarray | None: ...

    def build(self, setup: GuidanceSetup) -> Guidance | tuple[Guidance, Guidance]: ...


def reference(path: str | Path, *, noise_sigma: float = 0.0, weights: dict[str, float] | None = None,
              prim: str | None = None) -> "ReferenceRecipe":
    """Sculpt toward a target shape: a USD stage (its one mesh, or the mesh `prim` names, placed
    by its world transform) or a mesh file (.obj, .ply, .stl, .off, .glb, .gltf; taken to be in the
    edited prim's local space). `noise_sigma` adds per-view Gaussian pixel noise to the target
    renders (a robustness test)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"reference {path}: no such file")
    if noise_sigma < 0:
        raise InputError(f"reference noise {noise_sigma}: must be >= 0")
    from magicclay.usd.read import MESH_SUFFIXES

    if prim is not None and path.suffix.lower() in MESH_SUFFIXES:
        raise InputError(f"reference {path}: a mesh file has no prims; --reference-prim names a mesh of a USD stage")
    return ReferenceRecipe(path, float(noise_sigma), dict(REFERENCE_WEIGHTS if weights is None else weights), prim)


def sds(model: str | Path | None = None, prompt: str | None = None, *,
        embeddings: str | Path | None = None) -> "SDSRecipe":
    """Score distillation toward `prompt` with a local diffusers folder (Stable Diffusion 1.5/2.x,
    DeepFloyd IF or a shape prior, safetensors only); `model=None` is the bundled shape prior
    (magicclay.guidance.shape_prior), said as a notice on the `magicclay` logger. `embeddings`
    instead of the prompt: a file of `magicclay-usd embed-prompt` (the prompt embedded beforehand,
    so the text encoder is never loaded; its prompt is the edit's). The SDS settings are the
    edit's `config.sds_low` (the SDF render's term) and `config.sds_high` (the mesh-guided render's)."""
    if model is None:
        from magicclay.guidance.shape_prior import bundled_prior, default_notice

        model = bundled_prior()
        logging.getLogger("magicclay").info(default_notice(model))
    model = Path(model)
    if not model.is_dir():
        raise InputError(f"model {model}: not a folder")
    if embeddings is not None:
        embeddings = Path(embeddings)
        from magicclay.guidance.score_distillation import read_prompt_embeddings

        stored = read_prompt_embeddings(embeddings)[0]["prompt"]
        if prompt is not None and prompt != stored:
            raise InputError(f"--prompt-embeddings {embeddings}: holds {stored!r}, not the prompt {prompt!r}")
        return SDSRecipe(model, stored, embeddings)
    if not prompt:
        raise InputError("sds guidance needs a non-empty prompt")
    return SDSRecipe(model, prompt)


@dataclass
class ReferenceRecipe:
    path: Path
    noise_sigma: float
    weights: dict[str, float]
    prim: str | None = None
    name: str = "reference"
    # The target as read (framing, building and generate's bounds share one read of the file),
    # and its last placement with the input it was placed for.
    _read: object | None = field(default=None, repr=False, compare=False)
    _placed: tuple[object, tuple[np.ndarray, np.ndarray]] | None = field(default=None, repr=False, compare=False)

    def describe(self) -> dict[str, Any]:
        described = {"reference": str(self.path.resolve()), "noise_sigma": self.noise_sigma}
        return described if self.prim is None else {**described, "reference_prim": self.prim}

    def target(self, edit_input) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (N, 3) float32 in the prim's local space, faces (M, 3) int64)."""
        if self._read is None:
            from magicclay.usd.read import read_reference_mesh

            self._read = read_reference_mesh(self.path, self.prim)
        if self._placed is None or self._placed[0] is not edit_input:
            self._placed = (edit_input, self._read.placed(edit_input))
        return self._placed[1]

    def target_points(self, edit_input) -> np.ndarray:
        return self.target(edit_input)[0]

    def build(self, setup: GuidanceSetup) -> Guidance:
        import torch

        from magicclay.guidance.target_renders import IMAGE_SUM, ReferenceGuidance
        from magicclay.hybrid.region import crop_target
        from magicclay.hybrid.renders import mesh_target_fn

        points, triangles = self.target(setup.edit_input)
        vertices = setup.plan.frame.normalization.to_frame(torch.from_numpy(points).to(setup.device))
        faces = torch.from_numpy(triangles).to(setup.device)
        if setup.plan.crop is not None:
            vertices, faces = crop_target(vertices, faces, setup.config.render.volume_bound_radius)
        return ReferenceGuidance(mesh_target_fn(vertices, faces, setup.plan.context), weights=self.weights,
                                 noise_sigma=self.noise_sigma, seed=setup.config.seed, reduction=IMAGE_SUM)


@dataclass(frozen=True)
class SDSRecipe:
    model: Path
    prompt: str
    embeddings: Path | None = None
    name: str = "sds"

    def describe(self) -> dict[str, Any]:
        described = {"prompt": self.prompt, "model": str(self.model)}
        return described if self.embeddings is None else {**described, "prompt_embeddings": str(self.embeddings.resolve())}

    def target_points(self, edit_input) -> None:
        return None

    @property
    def framing(self) -> str | None:
        """How a shape prior saw its training views ("region" for one trained on region-framed
        scenes), which an "auto" edit takes; None for other models."""
        from magicclay.guidance.shape_prior import trained_framing

        return trained_framing(self.model)

    def build(self, setup: GuidanceSetup) -> tuple[Guidance, Guidance]:
        from magicclay.guidance.score_distillation import load_diffusion_model, load_prompt_embeddings, sds_pair

        low, high = setup.config.sds_low, setup.config.sds_high
        model = load_diffusion_model(self.model, setup.device, low, text_encoder=self.embeddings is None)
        prompt = self.prompt if self.embeddings is None else load_prompt_embeddings(self.embeddings, model)
        return sds_pair(model, prompt, low, high, setup.config.seed)


@dataclass(frozen=True)
class ReadyGuidance:
    """A guidance object (or a (low, high) pair) the caller built: used as it is."""

    guidance: Guidance | tuple[Guidance, Guidance]

    @property
    def name(self) -> str:
        return distinct_guidances(self.guidance)[0].name

    def describe(self) -> dict[str, Any]:
        return distinct_guidances(self.guidance)[0].describe()

    def target_points(self, edit_input) -> None:
        return None

    def build(self, setup: GuidanceSetup) -> Guidance | tuple[Guidance, Guidance]:
        return self.guidance


def as_recipe(guidance) -> GuidanceRecipe:
    """`guidance` as a recipe: a recipe stays itself; a `Guidance` or a (low, high) pair of them is used as is."""
    if isinstance(guidance, tuple) and len(guidance) == 2 and all(isinstance(g, Guidance) for g in guidance):
        return ReadyGuidance(guidance)
    if isinstance(guidance, Guidance):
        return ReadyGuidance(guidance)
    if isinstance(guidance, GuidanceRecipe):
        return guidance
    raise InputError(f"guidance {guidance!r}: expected a recipe (magicclay.recipes.reference, .sds, .from_name) "
                     "or a Guidance object")


def describe_built(guidance: Guidance | tuple[Guidance, Guidance]) -> dict[str, Any]:
    """The built guidance's own settings for the provenance: one backend's, or {"low", "high"} of a pair."""
    objects = distinct_guidances(guidance)
    return objects[0].describe() if len(objects) == 1 else {"low": objects[0].describe(), "high": objects[1].describe()}


BUILT_IN: dict[str, Callable[..., GuidanceRecipe]] = {"reference": reference, "sds": sds}


def registered() -> list[str]:
    """Names `from_name` knows: the built-ins and the `magicclay.guidance` entry points."""
    return sorted({*BUILT_IN, *(point.name for point in entry_points(group=ENTRY_POINT_GROUP))})


def from_name(name: str, **options: Any) -> GuidanceRecipe:
    """The guidance registered as `name` (a built-in first, then an entry point), made with
    `options`, the keyword arguments of its constructor. The constructor returns a recipe or a
    ready `Guidance`."""
    constructor = BUILT_IN.get(name)
    if constructor is None:
        points = [point for point in entry_points(group=ENTRY_POINT_GROUP) if point.name == name]
        if not points:
            raise InputError(f"--guidance {name}: no such guidance (known: {', '.join(registered())}; a package "
                             f"registers one under the {ENTRY_POINT_GROUP!r} entry points)")
        constructor = points[0].load()
    try:
        made = constructor(**options)
    except TypeError as error:  # an option the constructor does not take
        raise InputError(f"--guidance {name}: {error}") from None
    return as_recipe(made)


def write_prompt_embeddings(out: str | Path, prompt: str, *, negative_prompt: str = "", model: str | Path | None = None,
                            device: str = "auto") -> tuple[Path, str]:
    """`prompt` embedded once by the text encoder of the diffusers folder `model` (None: the bundled
    shape prior) and written to `out`, for `sds(model, embeddings=out)`, whose edits then never load
    the encoder; returns (the model's folder, its backbone)."""
    from magicclay.guidance.score_distillation import embed_prompt, load_diffusion_model, save_prompt_embeddings
    from magicclay.guidance.shape_prior import bundled_prior
    from magicclay.hybrid.loop import resolve_device
    from magicclay.settings import LOW_RES_SDF

    folder = Path(model) if model is not None else bundled_prior()
    loaded = load_diffusion_model(folder, resolve_device(device), LOW_RES_SDF, denoiser=False)
    save_prompt_embeddings(out, embed_prompt(loaded, prompt, negative_prompt), loaded.backbone)
    return folder, loaded.backbone
