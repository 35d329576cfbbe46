#!/usr/bin/env bash
# The README's Cycles close-ups of the demo edit, rendered by Blender from its own USD import:
#   pipelines/blender/readme_closeups.sh [DEMO_FOLDER]   (default: magicclay-demo, what `make demo` writes)
# Needs the Blender venv that `make test` builds (.venv-blender, bpy).
set -euo pipefail
cd "$(dirname "$0")/../.."
demo=${1:-magicclay-demo}
python=${BLENDER_PYTHON:-.venv-blender/bin/python}
out=docs/images
# Spot's head in Blender's Z-up frame (the stage is Y-up: (x, y, z) -> (x, -z, y)), seen from its
# right and a little in front, so the horn on the forehead stands in profile.
view=(--centre=0,0.55,0.7 --radius 0.4 --view=1,0.35,0.15)
report=$(mktemp)
"$python" pipelines/blender/probe.py "$demo/spot.asset.usdc" "$report" --render "$out/closeup-before.png" "${view[@]}"
"$python" pipelines/blender/probe.py "$demo/spot.usda" "$report" --render "$out/closeup-after.png" "${view[@]}"
"$python" pipelines/blender/probe.py "$demo/spot.usda" "$report" --render "$out/closeup-after-grey.png" "${view[@]}" --grey
rm -f "$report"
