"""Wedge collection: candidate shot layers (one per seed) gathered into one variant set, best first.

A wedge writes, per seed N, `candidates/seed-N.usda` (a shot layer whose sublayers are the
edit layer over the untouched asset), `candidates/seed-N.json` (the edit report) and
`candidates/seed-N/` (preview PNGs). `collect_candidates` writes one stage in which the
model root prim of the edited mesh (its top-level ancestor, e.g. /Spot for /Spot/Mesh)
carries the variant set `magicclayCandidate`; variant `seed_N` references that prim from
`seed-N.usda`. A reference targets the candidate's whole layer stack, so each variant
composes exactly the candidate's edit over the asset, and prim paths stay as they were.
Variants cannot hold sublayers, which is why this is a reference and not a sublayer.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from pxr import Sdf, Usd

from magicclay.atomic import check_writable_folder, replace_file, temporary_path
from magicclay.errors import InputError
from magicclay.usd.history import HISTORY_KEY, WRITABLE_ROOT_SUFFIXES, copy_stage_metadata
from magicclay.usd.stage import find_mesh, open_stage
from magicclay.usd.validate import check_mesh, validation_errors

VARIANT_SET = "magicclayCandidate"
CANDIDATE_PATTERN = re.compile(r"^seed-(\d+)\.usd[ac]?$")
# Candidates are offered best first, compared on the quality figures of their reports in this
# order: the flaw an artist rejects a mesh for first decides, the next breaks ties.
QUALITY_RANKING = ("self_intersecting", "folded_edges", "slivers", "seam_ridge_p95_deg", "charts_per_1000_faces")


@dataclass
class Candidate:
    """One wedge result: the shot layer of seed `seed`, and its edit report if one was written."""

    seed: int
    root_layer: Path
    report: dict | None = None

    @property
    def variant_name(self) -> str:
        return f"seed_{self.seed}"

    @property
    def preview_dir(self) -> Path:
        return self.root_layer.with_suffix("")

    @property
    def quality(self) -> dict | None:
        return (self.report or {}).get("quality") or None

    def quality_line(self) -> str:
        """The figures an artist looks at first, for the contact sheet ('' without a report)."""
        q = self.quality
        if q is None:
            return ""
        return (f"intersect {100 * q['self_intersecting']:.1f}%  fold {100 * q['folded_edges']:.1f}%  "
                f"sliver {100 * q['slivers']:.1f}%  ridge {q['seam_ridge_p95_deg']:.1f} deg  "
                f"charts/1k {q.get('charts_per_1000_faces', float('nan')):.1f}")


def rank_by_quality(candidates: list[Candidate]) -> list[Candidate]:
    """Candidates best first: by their figures in QUALITY_RANKING order, then by seed; those
    whose report has no figures come last, by seed."""

    def key(candidate: Candidate):
        figures = candidate.quality
        if figures is None:
            return (1, (), candidate.seed)
        return (0, tuple(figures.get(name, float("inf")) for name in QUALITY_RANKING), candidate.seed)

    return sorted(candidates, key=key)


@dataclass
class CollectResult:
    stage_path: Path
    model_path: str
    mesh_path: str
    variants: list[str]


def find_candidates(folder: Path) -> tuple[list[Candidate], list[str]]:
    """Candidates `seed-N.usd[ac]` in `folder`, by seed; and a note per seed whose report says it failed.

    A seed whose JSON report carries `error` is skipped even if a shot layer is present, since
    a failed edit never wrote its root layer last (a stale file is from an earlier run).
    """
    if not folder.is_dir():
        raise InputError(f"--candidates {folder}: no such folder")
    candidates, skipped = [], []
    for path in sorted(folder.iterdir()):
        match = CANDIDATE_PATTERN.match(path.name)
        if not match:
            continue
        report = _read_report(path.with_suffix(".json"))
        if report is not None and report.get("error"):
            skipped.append(f"{path.name}: the edit failed (exit {report.get('exit_code', '?')}): {report['error']}")
            continue
        candidates.append(Candidate(seed=int(match.group(1)), root_layer=path.resolve(), report=report))
    if not candidates:
        raise InputError(f"--candidates {folder}: no successful seed-N.usda candidate layers")
    seeds = [c.seed for c in candidates]
    if len(set(seeds)) != len(seeds):
        raise InputError(f"--candidates {folder}: a seed appears twice (e.g. seed-1.usda and seed-1.usdc)")
    return sorted(candidates, key=lambda c: c.seed), skipped


def _read_report(path: Path) -> dict | None:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable edit report: {exc}") from None


def collect_candidates(output: Path, candidates: list[Candidate], prim_path: str | None = None, notes: dict | None = None) -> CollectResult:
    """Write the stage `output` holding every candidate as a variant of the edited mesh's model root.

    `prim_path` is the edited mesh (default: the only mesh of the first candidate). Every
    variant is composed and checked (`check_mesh`) in the file as written before it replaces
    `output`; a variant that does not validate fails the whole collect with nothing written.
    `notes` (JSON-able) go into the layer's customLayerData beside the candidate list.
    """
    if output.suffix not in WRITABLE_ROOT_SUFFIXES:
        raise InputError(f"{output}: the collected stage must end in .usda, .usdc or .usd")
    check_writable_folder(output.parent)
    first = open_stage(candidates[0].root_layer)
    mesh_path = str(find_mesh(first, prim_path).GetPath())
    model_path = Sdf.Path(mesh_path).GetPrefixes()[0]
    layer = _author_variants(output, first, candidates, model_path, notes or {})
    with temporary_path(output) as temp:
        if not layer.Export(str(temp), comment="magicclay-usd collect"):
            raise OSError(f"{output}: could not write layer")
        _check_variants(temp, candidates, model_path, mesh_path)
        replace_file(temp, output)
    return CollectResult(stage_path=output, model_path=str(model_path), mesh_path=mesh_path, variants=[c.variant_name for c in candidates])


def collect_wedge(output: Path, candidates: Path, prim: str | None = None) -> tuple[CollectResult, Path, list[str]]:
    """The wedge candidates in the folder `candidates` (seed-N.usda, seed-N.json, seed-N/) as one
    variant set in the stage `output`, best quality first, and their contact sheet beside it:
    (the collected stage, the sheet, warnings)."""
    found, skipped = find_candidates(candidates)
    found = rank_by_quality(found)
    sheet = contact_sheet_path(output)
    with temporary_path(sheet) as staged:  # drawn before the stage is written, moved in after it
        warnings = skipped + write_contact_sheet(staged, found)
        result = collect_candidates(output, found, prim, notes={"contact_sheet": sheet.name, "skipped": skipped})
        replace_file(staged, sheet)
    return result, sheet, warnings


def _author_variants(output: Path, first: Usd.Stage, candidates: list[Candidate], model_path: Sdf.Path, notes: dict) -> Sdf.Layer:
    layer = Sdf.Layer.CreateAnonymous(output.name)
    copy_stage_metadata(first, layer)
    layer.pseudoRoot.SetInfo("defaultPrim", model_path.name)
    stage = Usd.Stage.Open(layer)
    prim = stage.DefinePrim(model_path, first.GetPrimAtPath(model_path).GetTypeName())
    variant_set = prim.GetVariantSets().AddVariantSet(VARIANT_SET)
    for candidate in candidates:
        candidate_stage = Usd.Stage.Open(str(candidate.root_layer))  # prims hold their stage only weakly
        if not candidate_stage.GetPrimAtPath(model_path):
            raise InputError(f"{candidate.root_layer}: has no prim {model_path} (the candidates disagree)")
        variant_set.AddVariant(candidate.variant_name)
        variant_set.SetVariantSelection(candidate.variant_name)
        with variant_set.GetVariantEditContext():
            prim.GetReferences().AddReference(os.path.relpath(candidate.root_layer, output.parent), model_path)
    variant_set.SetVariantSelection(candidates[0].variant_name)
    record = {
        **notes,
        "variant_set": VARIANT_SET,
        "candidates": [
            {"variant": c.variant_name, "seed": c.seed, "layer": os.path.relpath(c.root_layer, output.parent),
             "edit_id": (c.report or {}).get("edit_id")}
            for c in candidates
        ],
    }
    layer.customLayerData = {HISTORY_KEY: json.dumps(record, sort_keys=True)}
    return layer


def _check_variants(written: Path, candidates: list[Candidate], model_path: Sdf.Path, mesh_path: str) -> None:
    """Compose each variant of the written file; selections go to the session layer, never the file."""
    stage = Usd.Stage.Open(str(written))
    stage.SetEditTarget(stage.GetSessionLayer())
    variant_set = stage.GetPrimAtPath(model_path).GetVariantSets().GetVariantSet(VARIANT_SET)
    for candidate in candidates:
        variant_set.SetVariantSelection(candidate.variant_name)
        baseline = validation_errors(Usd.Stage.Open(str(candidate.root_layer)))
        problems = check_mesh(stage, mesh_path, baseline_errors=baseline)
        if problems:
            raise InputError(f"{candidate.root_layer}: variant {candidate.variant_name} does not compose to a valid mesh: {problems[0]}")


# Contact sheet: one row per candidate, one column per preview image name. Rows are
# TILE_PIXELS tall; a column is as wide as its widest preview at that height (turntables are
# strips of views), between one and MAX_TILE_ASPECT tile heights.
TILE_PIXELS = 256
MAX_TILE_ASPECT = 8.0
MAX_COLUMNS = 8
LABEL_PIXELS = 16
LABEL_MARGIN = 4
RGB = (0, 1, 2)
PLACEHOLDER_RGB = (0.3, 0.3, 0.3)
LETTERBOX_RGB = (0.0, 0.0, 0.0)
LABEL_RGB = (1.0, 1.0, 1.0)
PREVIEW_SUFFIX = ".png"
# What `edit --preview` writes, in reading order; other PNGs follow by name.
PREVIEW_ORDER = ("before.png", "after.png", "density.png", "losses.png")


def contact_sheet_path(stage_path: Path) -> Path:
    return stage_path.with_name(f"{stage_path.stem}.contact-sheet.png")


def preview_columns(candidates: list[Candidate]) -> tuple[list[str], list[str]]:
    """The union of the candidates' preview PNG names in PREVIEW_ORDER (at most MAX_COLUMNS), and warnings."""
    found = {p.name for c in candidates for p in _previews_of(c)}
    names = sorted(found, key=lambda name: (PREVIEW_ORDER.index(name) if name in PREVIEW_ORDER else len(PREVIEW_ORDER), name))
    warnings = [f"{c.preview_dir}: no preview images; placeholder tiles" for c in candidates if not _previews_of(c)]
    if len(names) > MAX_COLUMNS:
        warnings.append(f"{len(names)} preview names; the contact sheet shows the first {MAX_COLUMNS}")
    return names[:MAX_COLUMNS], warnings


def _previews_of(candidate: Candidate) -> list[Path]:
    return sorted(candidate.preview_dir.glob(f"*{PREVIEW_SUFFIX}")) if candidate.preview_dir.is_dir() else []


def write_contact_sheet(path: Path, candidates: list[Candidate], tile: int = TILE_PIXELS) -> list[str]:
    """Write an 8-bit RGB PNG: row r is candidate r, `tile` pixels tall; column c is preview name c,
    `column_width` wide; each image is fitted (letterboxed) into its cell and labelled.

    Missing or unreadable previews become labelled grey cells; returns one warning per gap.
    """
    import OpenImageIO as oiio

    names, warnings = preview_columns(candidates)
    names = names or [""]
    widths = [column_width([c.preview_dir / name for c in candidates], tile) if name else tile for name in names]
    lefts = [sum(widths[:i]) for i in range(len(widths))]
    sheet = oiio.ImageBuf(oiio.ImageSpec(sum(widths), tile * len(candidates), len(RGB), oiio.FLOAT))
    for row, candidate in enumerate(candidates):
        for name, left, width in zip(names, lefts, widths):
            label = f"{candidate.variant_name} {Path(name).stem}"
            detail = candidate.quality_line() if left == 0 else ""
            image, problem = _cell(candidate.preview_dir / name if name else None, width, tile, label, detail)
            if problem and _previews_of(candidate):
                warnings.append(f"{candidate.preview_dir / name}: {problem}; placeholder tile")
            oiio.ImageBufAlgo.paste(sheet, left, row * tile, 0, 0, image)
    with temporary_path(path) as temp:
        if not sheet.write(str(temp), oiio.UINT8):
            raise OSError(f"{path}: could not write the contact sheet: {sheet.geterror()}")
        replace_file(temp, path)
    return warnings


def column_width(images: list[Path], tile: int) -> int:
    """Pixels wide for `tile`-tall cells of these images: the widest aspect among the readable ones, clamped."""
    import OpenImageIO as oiio

    aspects = [1.0]
    for image in images:
        reader = oiio.ImageInput.open(str(image)) if image.is_file() else None
        if reader is not None:
            spec = reader.spec()
            reader.close()
            aspects.append(spec.width / max(spec.height, 1))
    oiio.geterror()  # unreadable files are reported when their cell is drawn
    return round(tile * min(max(aspects), MAX_TILE_ASPECT))


def _cell(image_path: Path | None, width: int, height: int, label: str, detail: str = ""):
    """A (height, width) RGB float cell of the image (letterboxed) or a placeholder; and what went wrong."""
    import OpenImageIO as oiio

    roi = oiio.ROI(0, width, 0, height, 0, 1, 0, len(RGB))
    problem = None
    if image_path is None or not image_path.is_file():
        problem = "missing"
    else:
        source = oiio.ImageBuf(str(image_path))
        if source.has_error or source.nchannels == 0:
            problem = f"unreadable ({source.geterror()})"
    if problem:
        image = oiio.ImageBufAlgo.fill(PLACEHOLDER_RGB, roi=roi)
        label = f"{label} ({problem})"
    else:
        # Grey previews repeat their one channel; alpha was associated on read, so RGB is over black.
        channels = RGB if source.nchannels >= len(RGB) else (0, 0, 0)
        fitted = oiio.ImageBufAlgo.fit(oiio.ImageBufAlgo.channels(source, channels), fillmode="letterbox", roi=roi)
        # `fit` keeps only the letterboxed data window; the bands (and the label) need pixels too.
        image = oiio.ImageBufAlgo.fill(LETTERBOX_RGB, roi=roi)
        oiio.ImageBufAlgo.paste(image, 0, 0, 0, 0, fitted)  # lands at its own data-window origin
    oiio.ImageBufAlgo.render_text(image, LABEL_MARGIN, LABEL_MARGIN + LABEL_PIXELS, label, LABEL_PIXELS, textcolor=LABEL_RGB)
    if detail:
        oiio.ImageBufAlgo.render_text(image, LABEL_MARGIN, height - LABEL_MARGIN, detail, LABEL_PIXELS, textcolor=LABEL_RGB)
    return image, problem
