"""One row of grey Cycles close-ups, as Blender imports each stage, side by side in one image:

    .venv/bin/python pipelines/blender/iteration_strip.py OUT.png STAGE [STAGE ...]

Each stage is rendered with the README close-ups' view of Spot's head (readme_closeups.sh) by
probe.py under the Blender venv ($BLENDER_PYTHON, default .venv-blender/bin/python).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

VIEW = ["--centre=0,0.55,0.7", "--radius", "0.4", "--view=1,0.35,0.15", "--grey"]
PROBE = Path(__file__).with_name("probe.py")


def render(stage: str, image: Path, python: str) -> np.ndarray:
    subprocess.run([python, str(PROBE), stage, str(image.with_suffix(".json")), "--render", str(image), *VIEW],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return oiio.ImageBuf(str(image)).get_pixels(oiio.UINT8)


def main() -> int:
    out, stages = sys.argv[1], sys.argv[2:]
    python = os.environ.get("BLENDER_PYTHON", ".venv-blender/bin/python")
    with tempfile.TemporaryDirectory() as folder:
        row = np.concatenate([render(stage, Path(folder) / f"{k}.png", python) for k, stage in enumerate(stages)], axis=1)
    strip = oiio.ImageBuf(oiio.ImageSpec(row.shape[1], row.shape[0], row.shape[2], oiio.UINT8))
    strip.set_pixels(oiio.ROI(), row)
    if not strip.write(out):
        raise SystemExit(f"iteration_strip: cannot write {out}: {strip.geterror()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
