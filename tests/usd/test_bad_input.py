"""Bad input: one line naming the problem, exit code 2, and no file created or changed."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess

import numpy as np
import pytest
from pxr import Usd, UsdGeom, Vt

from magicclay.cli import main
from magicclay.errors import EXIT_BAD_INPUT, InputError
from tests.usd.helpers import folder_digest, spot_stage


def _mesh_layer(path, names=("A",), nan=False, instanced=False):
    stage = Usd.Stage.CreateNew(str(path))
    for name in names:
        mesh = UsdGeom.Mesh.Define(stage, f"/{name}/Mesh")
        points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
        if nan:
            points[1, 0] = np.nan
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateFaceVertexCountsAttr([3])
        mesh.CreateFaceVertexIndicesAttr([0, 1, 2])
    if instanced:
        stage.GetPrimAtPath(f"/{names[0]}").SetInstanceable(True)
        inst = stage.DefinePrim("/Instance")
        inst.GetReferences().AddInternalReference(f"/{names[0]}")
        inst.SetInstanceable(True)
    stage.GetRootLayer().Save()
    return path


@contextlib.contextmanager
def read_only(folder):
    """chmod is not enough as root (which CI is), so fall back to the immutable attribute."""
    folder.chmod(0o555)
    immutable = os.access(folder, os.W_OK) and shutil.which("chattr")
    if immutable:
        subprocess.run(["chattr", "+i", str(folder)], check=True)
    try:
        if os.access(folder, os.W_OK):
            pytest.skip("cannot make a folder read-only on this machine")
        yield
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
        folder.chmod(0o755)


def _run_bad(capsys, folder, argv, expected):
    before = folder_digest(folder)
    assert main(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert expected in err, err
    assert folder_digest(folder) == before


def test_missing_file(tmp_path, capsys):
    _run_bad(capsys, tmp_path, ["inspect", str(tmp_path / "nope.usda")], "no such file")


def test_not_usd(tmp_path, capsys):
    (tmp_path / "bad.usda").write_text("this is not usd\n")
    _run_bad(capsys, tmp_path, ["select", str(tmp_path / "bad.usda"), "--faces", "0"], "not a USD stage")


def test_no_mesh(tmp_path, capsys):
    stage = Usd.Stage.CreateNew(str(tmp_path / "empty.usda"))
    stage.DefinePrim("/World", "Xform")
    stage.GetRootLayer().Save()
    _run_bad(capsys, tmp_path, ["select", str(tmp_path / "empty.usda"), "--faces", "0"], "no mesh prim")


def test_ambiguous_mesh(tmp_path, capsys):
    _mesh_layer(tmp_path / "two.usda", names=("A", "B"))
    _run_bad(capsys, tmp_path, ["select", str(tmp_path / "two.usda"), "--faces", "0"], "pass --prim with one of: /A/Mesh, /B/Mesh")


def test_unknown_prim(tmp_path, capsys):
    _mesh_layer(tmp_path / "one.usda")
    _run_bad(capsys, tmp_path, ["select", str(tmp_path / "one.usda"), "--prim", "/Nope", "--faces", "0"], "no prim at /Nope")


def test_selection_out_of_range(tmp_path, capsys):
    _mesh_layer(tmp_path / "one.usda")
    _run_bad(capsys, tmp_path, ["select", str(tmp_path / "one.usda"), "--faces", "0,7"], "index 7 out of range")


def test_empty_selection(tmp_path, capsys):
    stage_path, prim = spot_stage(tmp_path)
    _run_bad(capsys, tmp_path, ["select", str(stage_path), "--sphere", "9,9,9,0.1"], "selection is empty")


def test_bad_index_syntax(tmp_path, capsys):
    _mesh_layer(tmp_path / "one.usda")
    _run_bad(capsys, tmp_path, ["select", str(tmp_path / "one.usda"), "--faces", "3-1"], "runs backwards")


def test_nan_points(tmp_path, capsys):
    _mesh_layer(tmp_path / "nan.usda", nan=True)
    _run_bad(capsys, tmp_path, ["select", str(tmp_path / "nan.usda"), "--faces", "0"], "point 1 is not finite")


def test_instance_proxy(tmp_path, capsys):
    _mesh_layer(tmp_path / "inst.usda", instanced=True)
    _run_bad(capsys, tmp_path, ["select", str(tmp_path / "inst.usda"), "--prim", "/Instance/Mesh", "--faces", "0"], "instance proxy")


def test_read_only_output_folder(tmp_path, capsys):
    stage_path, _ = spot_stage(tmp_path)
    locked = tmp_path / "locked"
    locked.mkdir()
    with read_only(locked):
        _run_bad(capsys, tmp_path, ["select", str(stage_path), "--faces", "1-3", "--layer", str(locked / "sel.usda")], "not writable")


def test_a_single_time_sample_is_a_static_mesh(tmp_path):
    """Exporters write a static mesh as one sample; only an animation (several) is refused."""
    from magicclay.usd.read import check_not_animated

    stage_path, prim = spot_stage(tmp_path)
    stage = Usd.Stage.Open(str(stage_path))
    points = UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr()
    points.Set(points.Get(), 1.0)
    check_not_animated(stage, prim)
    points.Set(points.Get(), 2.0)
    with pytest.raises(InputError, match="points has 2 time samples"):
        check_not_animated(stage, prim)


def test_a_selection_layer_that_is_not_usd(tmp_path, capsys):
    stage_path, _ = spot_stage(tmp_path)
    (tmp_path / "junk.usda").write_text("this is not usd\n")
    _run_bad(capsys, tmp_path, ["select", str(stage_path), "--faces", "1-3", "--layer", str(tmp_path / "junk.usda")], "not a USD layer")
    _run_bad(capsys, tmp_path, ["select", str(stage_path), "--faces", "1-3", "--layer", str(tmp_path / "sel.txt")], "must end in .usda")
