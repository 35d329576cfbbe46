"""`magicclay-usd`: thin command-line shell over magicclay.api.

Exit codes: 0 ok, 1 bug, 2 bad input, 3 optimization failed, 4 interrupted (resumable).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from magicclay import __version__
from magicclay.errors import EXIT_BUG, EXIT_INTERRUPTED, EXIT_OK, InputError, MagicClayError, QualityGateError
from magicclay.threads import set_openmp_waiting, set_threads

CANCEL_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _add_inspect(sub) -> None:
    p = sub.add_parser("inspect", help="meshes, primvars, skinning, subsets, selection, topology and validation of a stage")
    p.add_argument("stage", type=Path)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(run=_run_inspect)


def _run_inspect(args) -> int:
    from magicclay import api

    report = api.describe_stage(args.stage)
    print(json.dumps(report, indent=2) if args.json else api.format_inspection(report))
    return EXIT_OK


def _add_select(sub) -> None:
    p = sub.add_parser("select", help="author the region to edit as a GeomSubset (family magicclay:selection)")
    p.add_argument("stage", type=Path)
    p.add_argument("--prim", help="mesh prim path (default: the only mesh)")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--faces", help="face indices, e.g. 1,2,5-9")
    how.add_argument("--points", help="point indices; selects faces whose points are all listed")
    how.add_argument("--sphere", help="x,y,z,r in the mesh's local space; selects faces whose centroid is inside")
    how.add_argument("--from-subset", metavar="NAME", help="copy the faces of another GeomSubset (e.g. a Maya/Houdini group)")
    p.add_argument("--layer", type=Path, help="author into this layer instead (created if missing)")
    p.set_defaults(run=_run_select)


def _run_select(args) -> int:
    from magicclay import api

    faces = api.parse_index_list(args.faces, "--faces") if args.faces else None
    points = api.parse_index_list(args.points, "--points") if args.points else None
    sphere = tuple(_floats(args.sphere, 4, "--sphere")) if args.sphere else None
    layer, prim, count = api.select_faces(args.stage, args.prim, faces=faces, points=points, layer_path=args.layer,
                                          sphere=sphere, from_subset=args.from_subset)
    print(f"selected {count} faces of {prim} in {layer}")
    return EXIT_OK


def _floats(text: str, count: int, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count:
        raise InputError(f"{option} {text!r}: expected {count} comma-separated numbers")
    return values


def _add_history(sub) -> None:
    p = sub.add_parser("history", help="list the edits of a stage, strongest first")
    p.add_argument("stage", type=Path)
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_run_history)


def _run_history(args) -> int:
    from magicclay import api

    records = api.list_history(args.stage)
    if args.json:
        print(json.dumps(records, indent=2))
        return EXIT_OK
    if not records:
        print("no edits")
    for r in records:
        what = r.get("prompt") or r.get("reference") or r.get("guidance", "")
        print(
            f"#{r['number']:<3} {r.get('date', ''):<25} {r.get('guidance', ''):<9} {what!s:<30} seed {r.get('seed', '-')}  "
            f"faces {r.get('faces_before', '?')} -> {r.get('faces_after', '?')}  {r['layer']}"
        )
    return EXIT_OK


def _add_revert(sub) -> None:
    p = sub.add_parser("revert", help="remove later edits from the sublayer list (files kept unless --delete)")
    p.add_argument("stage", type=Path)
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--last", action="store_true", help="undo the strongest edit")
    which.add_argument("--to", type=int, metavar="N", help="keep edits 1..N")
    p.add_argument("--delete", action="store_true", help="also delete the removed edits' files: layer, report and texture tiles")
    p.set_defaults(run=_run_revert)


def _run_revert(args) -> int:
    from magicclay import api

    removed, remaining = api.revert_edits(args.stage, keep=None if args.last else args.to, delete=args.delete)
    print(f"removed {removed} edit(s); {remaining} remain")
    return EXIT_OK


def _add_threads(p) -> None:
    p.add_argument("--threads", type=int, metavar="N",
                   help="torch threads (default: OMP_NUM_THREADS when set, else the cores this process may use)")


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="time the renderer, fields, remesher and optimizer on this machine")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the results here")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--only", action="append", default=[], help="suite to run (mesh, render, field, hybrid, region, reach, demo; sds only when named); repeatable")
    _add_threads(p)
    p.set_defaults(run=_run_bench)


def _run_bench(args) -> int:
    from magicclay import api

    results = api.run_benchmarks(quick=args.quick, device=args.device, only=tuple(args.only))
    width = max(len(k) for k in results)
    for key, value in results.items():
        print(f"{key:<{width}}  {value:.4g}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    if args.json:
        api.write_bytes(args.json, json.dumps(results, indent=2).encode())
    return EXIT_OK


def _add_collect(sub) -> None:
    p = sub.add_parser("collect", help="gather wedge candidates (seed-N.usda) into one variant set, best quality first, plus a contact sheet")
    p.add_argument("output", type=Path, help="the collected stage to write, e.g. OUT/collected.usda")
    p.add_argument("--candidates", type=Path, required=True, help="folder of seed-N.usda shot layers, seed-N.json reports, seed-N/ previews")
    p.add_argument("--prim", help="the edited mesh prim (default: the only mesh); its model root gets the variant set")
    p.set_defaults(run=_run_collect)


def _run_collect(args) -> int:
    from magicclay import api

    result, sheet, warnings = api.collect_wedge(args.output, args.candidates, args.prim)
    for warning in warnings:
        print(f"magicclay-usd collect: warning: {warning}", file=sys.stderr)
    print(f"wrote {result.stage_path}: {result.model_path} variant set {api.VARIANT_SET} = {', '.join(result.variants)}; "
          f"contact sheet {sheet}")
    return EXIT_OK


def _add_edit_options(p) -> None:
    p.add_argument("--prompt", help="text prompt (sds guidance; also passed to a --guidance backend)")
    p.add_argument("--model", type=Path, help="local diffusers-format folder (safetensors weights); "
                                              "default with --prompt: the bundled shape prior")
    p.add_argument("--prompt-embeddings", type=Path, metavar="FILE",
                   help="the prompt as `embed-prompt` wrote it, with --model (its text encoder is then never loaded)")
    p.add_argument("--reference", type=Path, help="target mesh or USD stage to sculpt toward (reference guidance)")
    p.add_argument("--reference-prim", metavar="PATH", help="the mesh of a --reference stage that holds several")
    p.add_argument("--noise", type=float, default=0.0, help="Gaussian pixel noise sigma on reference renders")
    p.add_argument("--guidance", metavar="NAME",
                   help="a guidance registered under the 'magicclay.guidance' entry points (or a built-in: reference, sds)")
    p.add_argument("--guidance-option", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument of the --guidance constructor; VALUE is read as TOML (1.5, true, \"text\") "
                        "or else taken as text; repeatable")
    p.add_argument("--iterations", type=int)
    p.add_argument("--seed", type=int, help="random seed (default: the --config file's, else 0)")
    p.add_argument("--resolution", type=int, help="mesh render size (the SDF volume render is capped at 128)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="default: the --config file's, else auto")
    p.add_argument("--subdivision-levels", type=int, metavar="N",
                   help="a subdivision surface is optimised and judged on its cage refined N times (default 2, 1 to 4)")
    _add_threads(p)
    p.add_argument("--preset", choices=("draft", "final"),
                   help="a named schedule under --config and the flags. draft: 200 iterations at 64² with a CPU-sized "
                        "field, about a minute end to end for Spot's head on one core of a 2-core CPU. final (the "
                        "default): the paper's 10,000 iterations at 512², about 9 s an iteration on that core, so a day; "
                        "GPU costs not measured yet (docs/benchmarks.md)")
    p.add_argument("--config", type=Path, help="TOML file overriding EditConfig fields")
    p.add_argument("--json", type=Path, metavar="REPORT", help="write the JSON report here (also on failure)")
    p.add_argument("--preview", type=Path, metavar="DIR", help="write before/after turntables and a loss plot here")
    p.add_argument("--log", type=Path, metavar="FILE", help="append every iteration's loss terms here, one JSON line each")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint of an interrupted identical run")
    p.add_argument("--texture-format", choices=("png", "exr"), default="png", help="baked texture: 8-bit sRGB PNG or half linear EXR")
    p.add_argument("--texture-resolution", type=int, help="texels per side of the baked tile (default: the original's density)")
    p.add_argument("--colors", choices=("texture", "displaycolor"), default="texture", help="untextured inputs: bake a texture or author displayColor")
    p.add_argument("--no-texture-transfer", dest="texture_transfer", action="store_false",
                   help="bake the appearance field's colours everywhere, also where the new surface lies on the old one")
    p.add_argument("--no-quality-gate", dest="quality_gate", action="store_false",
                   help="write the edit even when a quality figure leaves its bounds ([quality] in --config)")


def _add_edit(sub) -> None:
    p = sub.add_parser("edit", help="sculpt the selected region toward a prompt or a reference and record it as a new layer")
    p.add_argument("stage", type=Path)
    p.add_argument("--prim")
    p.add_argument("--selection", help="GeomSubset or vertex primvar naming the region (default: family magicclay:selection)")
    p.add_argument("--output", type=Path, metavar="ROOT.usda", help="write a new shot layer here; the input stays untouched")
    _add_edit_options(p)
    p.set_defaults(run=_run_edit)


def _recipe(args):
    """The guidance the flags ask for: --guidance NAME, --reference FILE, or --prompt with --model."""
    from magicclay import api

    if args.guidance is not None:
        if args.reference is not None or args.model is not None or args.prompt_embeddings is not None:
            raise InputError("pass --guidance NAME without --reference, --model or --prompt-embeddings")
        options = dict(_option(text) for text in args.guidance_option)
        if args.prompt is not None:
            options.setdefault("prompt", args.prompt)
        return api.from_name(args.guidance, **options)
    if args.guidance_option:
        raise InputError("--guidance-option needs --guidance NAME")
    if args.reference_prim is not None and args.reference is None:
        raise InputError("--reference-prim needs --reference STAGE")
    if args.reference is not None:
        if args.prompt is not None or args.prompt_embeddings is not None:
            raise InputError("pass either --reference or --prompt, not both")
        return api.reference(args.reference, noise_sigma=args.noise, prim=args.reference_prim)
    if args.prompt_embeddings is not None:
        return api.sds(args.model, args.prompt, embeddings=args.prompt_embeddings)
    if args.prompt is None:
        raise InputError("edit needs --reference FILE, --prompt TEXT (with --model DIR, or the bundled shape prior) "
                         "or --guidance NAME")
    return api.sds(args.model, args.prompt)


def _option(text: str) -> tuple[str, object]:
    """KEY=VALUE with VALUE read as a TOML value, or kept as text when it is not one."""
    import tomllib

    key, equals, value = text.partition("=")
    if not equals or not key.strip():
        raise InputError(f"--guidance-option {text!r}: expected KEY=VALUE")
    try:
        return key.strip(), tomllib.loads(f"value = {value}")["value"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value


def _edit_call(args) -> dict:
    """The keyword arguments `magicclay.edit` and `generate` share, from the flags."""
    from magicclay import api

    return {
        "config": api.build_config(args.config, args.seed, args.device, args.iterations, args.resolution, args.quality_gate,
                                   preset=args.preset, subdivision_levels=args.subdivision_levels),
        "events": [api.ProgressPrinter()] + ([api.LossLog(args.log)] if args.log is not None else []),
        "resume": args.resume,
        "bake": api.BakeOptions(texture_format=args.texture_format, texture_resolution=args.texture_resolution,
                                colors=args.colors, texture_transfer=args.texture_transfer),
        "preview": args.preview,
    }


def _reported(args, stage: Path, call: Callable[..., object]):
    """`call(recipe, cancel=..., **options)` with the flags' guidance and options and SIGINT/SIGTERM
    turned into `cancel()`; its report, also on failure (bad options included), goes to `--json`."""
    from magicclay import api

    started = time.monotonic()
    _check_report_file("--json", args.json)  # the failure report goes there: it must be writable first
    try:
        _check_report_file("--log", args.log)
        recipe, options = _recipe(args), _edit_call(args)
        with cancel_on_signals() as cancel:
            report = call(recipe, cancel=cancel, **options).to_dict()
    except (Exception, KeyboardInterrupt) as exc:  # a second signal's KeyboardInterrupt is an interruption
        if args.json is not None:
            code = EXIT_INTERRUPTED if isinstance(exc, KeyboardInterrupt) else getattr(exc, "exit_code", EXIT_BUG)
            failed = {"tool_version": __version__, "stage": str(stage), "seed": args.seed, "error": str(exc) or type(exc).__name__,
                      "exit_code": code, "seconds": round(time.monotonic() - started, 3)}
            if isinstance(exc, QualityGateError):
                failed["quality"] = exc.figures
                failed["failed_faces"] = exc.faces
            api.write_report(args.json, failed)
        raise
    if args.json is not None:
        api.write_report(args.json, report)
    return report


def _check_report_file(option: str, path: Path | None) -> None:
    """`path` (--json, --log) must be a file in a writable folder before any work: the log is
    appended to from the first iteration, the report written at the end."""
    from magicclay import api

    if path is None:
        return
    if path.is_dir():
        raise InputError(f"{option} {path}: is a folder, not a file")
    api.check_writable_folder(path.parent, option)
    api.check_writable_file(path, option)


def _run_edit(args) -> int:
    from magicclay import api

    report = _reported(args, args.stage, lambda recipe, **options: api.edit(args.stage, recipe, prim=args.prim,
                                                                            selection=args.selection, output=args.output,
                                                                            **options))
    print(f"{report['edit_id']}: {report['faces_before']} -> {report['faces_after']} faces, "
          f"frozen max change {report['frozen_max_abs_change']}, layer {report['layer']}")
    return EXIT_OK


def _add_generate(sub) -> None:
    p = sub.add_parser("generate", help="text/reference-to-3D: a primitive, all selected, through the same edit path")
    p.add_argument("--output", type=Path, required=True, metavar="STAGE.usda")
    p.add_argument("--primitive", choices=("sphere", "cube"), default="sphere")
    _add_edit_options(p)
    p.set_defaults(run=_run_generate)


def _run_generate(args) -> int:
    from magicclay import api

    report = _reported(args, args.output, lambda recipe, **options: api.generate(args.output, recipe, primitive=args.primitive,
                                                                                 label=args.prompt, **options))
    print(f"{report['edit_id']}: generated {report['faces_after']} faces in {report['root_layer']}")
    return EXIT_OK


@contextlib.contextmanager
def cancel_on_signals():
    """A `cancel()` that turns true at the first SIGINT/SIGTERM (the run then checkpoints and
    stops); a second one interrupts at once. Outside the main thread signals stay the caller's."""
    requested = threading.Event()

    def handler(signum, frame):
        if requested.is_set():
            raise KeyboardInterrupt
        requested.set()

    try:
        previous = {s: signal.signal(s, handler) for s in CANCEL_SIGNALS}
    except ValueError:
        previous = {}
    try:
        yield requested.is_set
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


def _add_embed_prompt(sub) -> None:
    p = sub.add_parser("embed-prompt", help="embed a prompt once with a model's text encoder, for edits that then "
                                            "never load it (--prompt-embeddings; IF's T5 is 4.7 billion weights)")
    p.add_argument("--model", type=Path, help="local diffusers-format folder (its tokenizer and text encoder); "
                                              "default: the bundled shape prior")
    p.add_argument("--prompt", required=True)
    p.add_argument("--negative-prompt", default="", help="must match the edit's [sds_low] and [sds_high] negative_prompt")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.safetensors")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.set_defaults(run=_run_embed_prompt)


def _run_embed_prompt(args) -> int:
    from magicclay import api

    folder, backbone = api.write_prompt_embeddings(args.out, args.prompt, negative_prompt=args.negative_prompt, model=args.model,
                                                   device=args.device)
    print(f"wrote {args.out}: {args.prompt!r} embedded by {folder} ({backbone})")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="magicclay-usd", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"magicclay-usd {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_inspect, _add_select, _add_edit, _add_generate, _add_embed_prompt, _add_history, _add_revert, _add_collect,
                _add_bench, _add_demo):
        add(sub)
    return parser


def _add_demo(sub) -> None:
    from magicclay.api import DEMO_ITERATIONS, DEMO_RESOLUTION

    p = sub.add_parser("demo", help="the bundled Spot: select its head and sculpt it toward Spot-with-a-horn, "
                                    "then toward a prompt through the bundled shape prior")
    p.add_argument("--out", type=Path, default=Path("magicclay-demo"))
    p.add_argument("--iterations", type=int, default=DEMO_ITERATIONS)
    p.add_argument("--resolution", type=int, default=DEMO_RESOLUTION)
    p.add_argument("--no-prompt-edit", dest="prompt_edit", action="store_false",
                   help="only the reference-guided edit (not the prompt-guided one in OUT/prompt)")
    _add_threads(p)
    p.set_defaults(run=_run_demo)


def _run_demo(args) -> int:
    from magicclay import api

    return api.run_demo(args.out, iterations=args.iterations, resolution=args.resolution, prompt_edit=args.prompt_edit)


# A comma-separated list of numbers whose first starts with a minus sign ("-0.1,0.5,0.2,0.3"):
# argparse takes it for an option unless it is a single plain number.
NEGATIVE_NUMBER_LIST = re.compile(r"-(\d+\.?\d*|\.\d+)(e[-+]?\d+)?(,[-+]?(\d+\.?\d*|\.\d+)(e[-+]?\d+)?)*", re.IGNORECASE)


def join_negative_values(argv: list[str]) -> list[str]:
    """`--option -0.1,0.5` as `--option=-0.1,0.5`, so numeric list options take negative values."""
    joined = []
    for token in argv:
        previous = joined[-1] if joined else ""
        if previous.startswith("--") and previous != "--" and "=" not in previous and NEGATIVE_NUMBER_LIST.fullmatch(token):
            joined[-1] = f"{previous}={token}"
        else:
            joined.append(token)
    return joined


def main(argv: list[str] | None = None) -> int:
    set_openmp_waiting()
    _log_notices()
    parser = build_parser()
    args = parser.parse_args(join_negative_values(sys.argv[1:] if argv is None else argv))
    if hasattr(args, "threads"):
        if args.threads is not None and args.threads < 1:
            parser.error(f"--threads {args.threads}: must be at least 1")
        set_threads(args.threads)
    try:
        return args.run(args)
    except MagicClayError as exc:
        print(f"magicclay-usd {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"magicclay-usd {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


class _StderrNotices(logging.Handler):
    """One line per record on sys.stderr as it is when the record comes (a host or pytest may swap it)."""

    def emit(self, record: logging.LogRecord) -> None:
        print(f"magicclay-usd: {record.getMessage()}", file=sys.stderr)


def _log_notices() -> None:
    """The library's notices (the `magicclay` logger) on stderr."""
    logger = logging.getLogger("magicclay")
    if not any(isinstance(h, _StderrNotices) for h in logger.handlers):
        logger.addHandler(_StderrNotices())
        logger.setLevel(logging.INFO)


if __name__ == "__main__":
    sys.exit(main())
