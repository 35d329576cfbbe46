#!/usr/bin/env bash
# The README's Cycles close-ups of a subdivision-cage edit: Blender's own Suzanne cage (exported by
# Blender's USD exporter), her nose sculpted toward a lengthened copy of her cage, imported back
# with Blender's subdivision and drawn with the cage's wireframe:
#   pipelines/blender/cage_closeups.sh [WORK_FOLDER [ITERATIONS]]   (defaults: a temporary folder, 200)
# Needs the Blender venv that `make test` builds (.venv-blender, bpy) and the project's .venv.
set -euo pipefail
cd "$(dirname "$0")/../.."
work=${1:-$(mktemp -d)}
iterations=${2:-200}
python=${BLENDER_PYTHON:-.venv-blender/bin/python}
cli=${MAGICCLAY_USD:-.venv/bin/magicclay-usd}
out=docs/images
mkdir -p "$work"
"$python" pipelines/blender/suzanne_cage.py "$work" --sculpt nose > /dev/null
"$cli" select "$work/suzanne.usda" --sphere=0,-0.83,-0.2,0.45
"$cli" edit "$work/suzanne.usda" --reference "$work/suzanne-nose.usda" --preset draft --iterations "$iterations" \
    --json "$work/report.json"
# Suzanne's nose from her left and a little below her eyes (the stage is Z up, as Blender).
view=(--subdivision 2 --grey --wire --centre=0,-0.5,-0.15 --radius 0.75 --view=1.2,-1,0.25)
report=$(mktemp)
"$python" pipelines/blender/probe.py "$work/suzanne.usda" "$report" --render "$out/cage-suzanne-before.png" "${view[@]}"
"$python" pipelines/blender/probe.py "$work/suzanne.shot.usda" "$report" --render "$out/cage-suzanne-after.png" "${view[@]}"
"$python" pipelines/blender/probe.py "$work/suzanne-nose.usda" "$report" --render "$out/cage-suzanne-target.png" "${view[@]}"
rm -f "$report"
