"""The edit history: each edit is a layer file in the root layer's sublayers, strongest first.

Layout beside the root layer `shot.usda`:
    shot.magicclay/edit-0001-<slug>.usdc   (+ its textures beside it)
    shot.magicclay/edit-0002-<slug>.usdc
and `shot.usda` sublayers [@shot.magicclay/edit-0002-…@, @shot.magicclay/edit-0001-…@, …].
Provenance lives in each layer's customLayerData["magicclay"] (a JSON string: Python lists
break layer metadata) and in MagicClayEditAPI on the edited prim.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdSkel

import magicclay
from magicclay.atomic import check_writable_file, check_writable_folder
from magicclay.errors import InputError
from magicclay.usd.stage import export_layer, open_layer

HISTORY_KEY = "magicclay"
EDIT_LAYER_PATTERN = re.compile(r"edit-(\d{4})-[a-z0-9-]*\.usd[ac]?$")
EDIT_API = "MagicClayEditAPI"
SLUG_LENGTH = 32
WRITABLE_ROOT_SUFFIXES = (".usda", ".usdc", ".usd")
# The shot root an edit writes beside a stage whose own root layer cannot take the history.
SHOT_SUFFIX = ".shot.usda"
STAGE_METADATA = ("upAxis", "metersPerUnit", "defaultPrim", "startTimeCode", "endTimeCode", "timeCodesPerSecond", "framesPerSecond")


@dataclass
class EditRecord:
    """One history entry as stored in its layer."""

    number: int
    edit_id: str
    layer_path: str
    sublayer_path: str
    provenance: dict
    muted: bool = False

    def to_json(self) -> dict:
        return {"number": self.number, "edit_id": self.edit_id, "layer": self.layer_path, "muted": self.muted, **self.provenance}


def slugify(text: str) -> str:
    slug = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:SLUG_LENGTH].strip("-")
    return slug or "edit"


def history_folder(root_layer_path: Path) -> Path:
    return root_layer_path.with_name(f"{root_layer_path.stem}.magicclay")


def list_edits(root_layer: Sdf.Layer, muted: set[str] | None = None) -> list[EditRecord]:
    """Edits in the root layer's sublayers, strongest first."""
    records = []
    for sublayer in root_layer.subLayerPaths:
        name = Path(sublayer).name
        match = EDIT_LAYER_PATTERN.match(name)
        if not match:
            continue
        resolved = root_layer.ComputeAbsolutePath(sublayer)
        layer = open_layer(resolved)
        provenance = json.loads(layer.customLayerData.get(HISTORY_KEY, "{}")) if layer else {}
        records.append(
            EditRecord(
                number=int(match.group(1)),
                edit_id=Path(name).stem,
                layer_path=resolved,
                sublayer_path=sublayer,
                provenance=provenance,
                muted=bool(muted) and resolved in muted,
            )
        )
    return records


def next_edit_number(root_layer: Sdf.Layer, folder: Path) -> int:
    """One more than any edit in the sublayers or already on disk (a reverted number is never reused)."""
    numbers = [r.number for r in list_edits(root_layer)]
    if folder.exists():
        numbers += [int(m.group(1)) for m in (EDIT_LAYER_PATTERN.match(p.name) for p in folder.iterdir()) if m]
    return max(numbers, default=0) + 1


def new_edit_layer(number: int, label: str, provenance: dict) -> tuple[str, Sdf.Layer]:
    """An anonymous layer for edit `number`, provenance stored JSON-safe."""
    edit_id = f"edit-{number:04d}-{slugify(label)}"
    layer = Sdf.Layer.CreateAnonymous(f"{edit_id}.usdc")
    record = {**provenance, "edit_id": edit_id, "number": number, "tool_version": magicclay.__version__}
    layer.customLayerData = {HISTORY_KEY: json.dumps(record, sort_keys=True)}
    return edit_id, layer


def record_counts(layer: Sdf.Layer, counts: dict) -> None:
    """Add what the writer measured to the layer's provenance record."""
    record = json.loads(layer.customLayerData.get(HISTORY_KEY, "{}"))
    layer.customLayerData = {HISTORY_KEY: json.dumps({**record, **counts}, sort_keys=True)}


def apply_edit_api(prim: Usd.Prim, edit_id: str, number: int, provenance: dict) -> None:
    """Provenance of the edit on the prim (authored into the stage's current edit target).

    Written without the schema registry: the `apiSchemas` list op and the schema's attributes
    (non-custom, its types) directly, the same layer content `ApplyAPI` and the schema's
    attributes write. A DCC's Python (Houdini, Maya, usdview) builds the registry before
    `magicclay` is imported, and a codeless schema registered after that is not seen."""
    # The edit target's own list op, not the composed one: that reads back as an explicit list,
    # and re-authoring it would drop what this layer already prepends (a baked material's binding).
    spec = prim.GetStage().GetEditTarget().GetPrimSpecForScenePath(prim.GetPath())
    schemas = (spec.GetInfo("apiSchemas") if spec is not None else None) or Sdf.TokenListOp()
    if EDIT_API not in schemas.GetAddedOrExplicitItems():
        schemas.prependedItems = [*schemas.prependedItems, EDIT_API]
        prim.SetMetadata("apiSchemas", schemas)
    values = {
        "magicclay:editId": (Sdf.ValueTypeNames.String, edit_id),
        "magicclay:editNumber": (Sdf.ValueTypeNames.Int, number),
        "magicclay:guidance": (Sdf.ValueTypeNames.String, provenance.get("guidance", "")),
        "magicclay:prompt": (Sdf.ValueTypeNames.String, provenance.get("prompt") or ""),
        "magicclay:seed": (Sdf.ValueTypeNames.Int, int(provenance.get("seed", 0))),
        "magicclay:date": (Sdf.ValueTypeNames.String, provenance.get("date", "")),
        "magicclay:toolVersion": (Sdf.ValueTypeNames.String, magicclay.__version__),
    }
    if provenance.get("reference"):
        values["magicclay:reference"] = (Sdf.ValueTypeNames.Asset, Sdf.AssetPath(provenance["reference"]))
    for name, (type_name, value) in values.items():
        prim.CreateAttribute(name, type_name, custom=False).Set(value)


def utc_now() -> str:
    return dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat()


def check_root_can_take_history(stage: Usd.Stage, prim_path: str, output: Path | None) -> None:
    """Edit layers go below the root layer, so the root must not hold opinions on the edited prim."""
    if output is not None:
        return
    root_path = Path(stage.GetRootLayer().realPath or stage.GetRootLayer().identifier)
    reason = _root_refusal(stage, prim_path)
    if reason is not None:
        raise InputError(f"{root_path}: {reason}; pass --output SHOT.usda")
    check_writable_folder(root_path.parent, "stage")


def check_history_outputs(root_path: Path, output: Path | None) -> None:
    """Fail before any work where the edit could not be written: an `output` that is not a
    layer or not in a writable folder, a history folder that cannot take files, a root layer
    that is read-only."""
    if output is not None:
        check_layer_suffix(output)
        check_writable_folder(output.parent, "--output")
        check_writable_file(output, "--output")
    else:
        check_writable_file(root_path, "the root layer", "; pass --output SHOT.usda")
    check_writable_folder(history_folder(root_path), "history")


def check_layer_suffix(path: Path, option: str = "--output") -> None:
    if path.suffix not in WRITABLE_ROOT_SUFFIXES:
        raise InputError(f"{option} {path}: must end in .usda, .usdc or .usd")


def _root_refusal(stage: Usd.Stage, prim_path: str) -> str | None:
    """Why the stage's root layer cannot take edit sublayers, or None."""
    root = stage.GetRootLayer()
    suffix = Path(root.realPath or root.identifier).suffix
    if suffix not in WRITABLE_ROOT_SUFFIXES:
        return f"a {suffix} root layer cannot take edit sublayers"
    for path in edited_prims(stage, prim_path):
        spec = root.GetPrimAtPath(path)
        if spec and has_opinions_on(spec):
            return f"the root layer itself defines {path}; edits are sublayers and would lose to it"
    return None


def edited_prims(stage: Usd.Stage, prim_path: str) -> list[str]:
    """The prims an edit of the mesh `prim_path` may author: the mesh (its subsets under it), its
    bound material and the texture shader the bake retargets (which may lie outside it), and
    its blend shapes."""
    from magicclay.usd.shading import find_diffuse_texture

    prim = stage.GetPrimAtPath(prim_path)
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    texture = find_diffuse_texture(stage, str(material.GetPath())) if material else None
    shapes = UsdSkel.BindingAPI(prim).GetBlendShapeTargetsRel()
    return [prim_path, *([str(material.GetPath())] if material else []), *([texture.shader_path] if texture else []),
            *(str(p) for p in (shapes.GetTargets() if shapes else []))]


def default_shot(stage: Usd.Stage, prim_path: str) -> tuple[Path, str] | None:
    """(`<stem>.shot.usda` beside the stage, why) when the stage's root layer cannot take edit
    sublayers (a flat DCC export defines the mesh in it; a package is read-only): the edit goes
    to that shot root, which sublayers the edits and then the stage, and later edits of the
    stage find it there. None when the root can take the history itself."""
    reason = _root_refusal(stage, prim_path)
    if reason is None:
        return None
    root = Path(stage.GetRootLayer().realPath)
    shot = root.with_name(f"{root.stem}{SHOT_SUFFIX}")
    if shot.exists():
        layer = open_layer(shot)
        listed = [Path(os.path.normpath(shot.parent / path)) for path in (layer.subLayerPaths if layer else [])]
        if root not in listed:
            raise InputError(f"{root}: {reason}, and {shot} exists but does not sublayer it; pass --output SHOT.usda")
    return shot, reason


def has_opinions_on(spec: Sdf.PrimSpec) -> bool:
    if any(True for _ in spec.properties):
        return True
    return any(has_opinions_on(child) for child in spec.nameChildren)


def save_edit(
    stage: Usd.Stage, edit_layer: Sdf.Layer, edit_id: str, output: Path | None, comment: str
) -> tuple[Path, Path]:
    """Write the edit layer, then (last) the root layer that lists it. Returns (layer path, root path)."""
    source_root = stage.GetRootLayer()
    root_path = output if output is not None else Path(source_root.realPath)
    folder = history_folder(root_path)
    check_writable_folder(folder, "history")
    layer_path = folder / f"{edit_id}.usdc"
    export_layer(edit_layer, layer_path, comment=comment)
    sublayer = os.path.relpath(layer_path, root_path.parent)
    if output is not None:
        root = _new_shot_layer(stage, output, sublayer)
    else:
        root = Sdf.Layer.FindOrOpen(str(root_path))
        root.Reload(force=True)  # read-modify-write under the stage lock: start from the file on disk
        root.subLayerPaths.insert(0, sublayer)
    export_layer(root, root_path, comment="magicclay-usd history")
    if output is None:
        root.Reload(force=True)
    return layer_path, root_path


def _new_shot_layer(stage: Usd.Stage, output: Path, first_sublayer: str) -> Sdf.Layer:
    check_layer_suffix(output)
    source = stage.GetRootLayer()
    layer = Sdf.Layer.CreateAnonymous(output.name)
    copy_stage_metadata(stage, layer)
    source_path = source.realPath or source.identifier
    layer.subLayerPaths = [first_sublayer, os.path.relpath(source_path, output.parent)]
    return layer


def copy_stage_metadata(stage: Usd.Stage, layer: Sdf.Layer) -> None:
    """Stage metadata is read from the root layer only, so a new root layer must carry it."""
    source, target = stage.GetRootLayer().pseudoRoot, layer.pseudoRoot
    for key in STAGE_METADATA:
        if source.HasInfo(key):
            target.SetInfo(key, source.GetInfo(key))
    if not target.HasInfo("upAxis"):
        target.SetInfo("upAxis", UsdGeom.GetStageUpAxis(stage))
    if not target.HasInfo("metersPerUnit"):
        target.SetInfo("metersPerUnit", UsdGeom.GetStageMetersPerUnit(stage))


def revert(root_layer_path: Path, keep: int, delete: bool = False) -> list[EditRecord]:
    """Drop every edit numbered above `keep` from the sublayers (files kept unless `delete`:
    then each edit's layer, report and texture tiles, `edit_files`)."""
    root = Sdf.Layer.FindOrOpen(str(root_layer_path))
    if root is None:
        raise InputError(f"{root_layer_path}: cannot open the root layer")
    removed = [r for r in list_edits(root) if r.number > keep]
    if not removed:
        return []
    paths = {r.sublayer_path for r in removed}
    root.subLayerPaths = [p for p in root.subLayerPaths if p not in paths]
    export_layer(root, root_layer_path, comment="magicclay-usd revert")
    root.Reload(force=True)
    if delete:
        for record in removed:
            for path in edit_files(record):
                path.unlink(missing_ok=True)
    return removed


def edit_files(record: EditRecord) -> list[Path]:
    """What an edit wrote beside its layer, the layer included: the files named `<edit_id>.*`
    in the layer's folder (the report `.json`, the UDIM tiles `.<tile>.png`)."""
    layer = Path(record.layer_path)
    return [layer, *(path for path in layer.parent.glob(f"{record.edit_id}.*") if path != layer)]


def mute_edit(stage: Usd.Stage, record: EditRecord, muted: bool = True) -> None:
    """Preview a revert in this session only (usdview's Layer Stack mutes the same way)."""
    (stage.MuteLayer if muted else stage.UnmuteLayer)(record.layer_path)
