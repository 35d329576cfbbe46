#!/usr/bin/env bash
# The README's Cycles close-ups of the demo edit, rendered by Blender from its own USD import:
#   pipelines/blender/readme_closeups.sh [DEMO_FOLDER]   (default: magicclay-demo, what `make demo` writes)
# Needs the Blender venv that `make test` builds (.venv-blender, bpy).
set -euo pipefail
cd "$(dirname "$0")/../.."
demo=${1:-magicclay-demo}
python=${BLENDER_PYTHON:-.venv-blender/bin/python}
out=docs/images
# Spot's head in Blender's Z-up frame (the stage is Y-up: (x, y, z) -> (x, -z, y)), seen from the
# front right and a little above.
view=(--centre=0,0.45,0.62 --radius 0.36 --view=0.7,1,0.45)
report=$(mktemp)
"$python" pipelines/blender/probe.py "$demo/spot.asset.usdc" "$report" --render "$out/closeup-before.png" "${view[@]}"
"$python" pipelines/blender/probe.py "$demo/spot.usda" "$report" --render "$out/closeup-after.png" "${view[@]}"
"$python" pipelines/blender/probe.py "$demo/spot.usda" "$report" --render "$out/closeup-after-grey.png" "${view[@]}" --grey
rm -f "$report"
