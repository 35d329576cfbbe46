"""Validation of the in-memory preview stage: findings and what it prints."""

from __future__ import annotations

from pxr import Sdf

from magicclay.usd.assets import build_spot_stage
from magicclay.usd.commit import compose_with
from magicclay.usd.stage import open_stage
from magicclay.usd.validate import validation_errors


def test_preview_stage_validates_without_anonymous_layer_warnings(tmp_path, capfd):
    stage_path, _ = build_spot_stage(tmp_path / "spot.usda")
    stage = open_stage(stage_path)
    composed = compose_with(stage, Sdf.Layer.CreateAnonymous("edit-0001-test.usdc"))
    assert validation_errors(composed) == validation_errors(stage)
    assert "anon:" not in capfd.readouterr().err
