"""Checkpoints: everything a run needs to continue bit-identically after SIGTERM or preemption.

One file written atomically (temporary file + rename) with torch.save; loaded with
weights_only=True, so a checkpoint cannot run code.
"""

from __future__ import annotations

from pathlib import Path

import torch

from magicclay.atomic import replace_file, temporary_path
from magicclay.errors import InputError
from magicclay.mesh import SurfaceMesh

# 2: the guidance's own state (an SDS generator) is saved too. 3: the NeuS variance has its own
# optimizer group (`sdf_optim.variance_lr`). 4: the mesh carries each vertex's position at
# iteration 0 (the loop's START_POSITION column).
FORMAT_VERSION = 4


def _mesh_state(mesh: SurfaceMesh) -> dict:
    return {
        "vertices": mesh.vertices.detach().cpu(),
        "faces": mesh.faces.cpu(),
        "frozen": mesh.frozen.cpu(),
        "vertex_attrs": {k: v.cpu() for k, v in mesh.vertex_attrs.items()},
        "face_attrs": {k: v.cpu() for k, v in mesh.face_attrs.items()},
    }


def _mesh_from(state: dict, device) -> SurfaceMesh:
    return SurfaceMesh(
        vertices=state["vertices"].to(device),
        faces=state["faces"].to(device),
        frozen=state["frozen"].to(device),
        vertex_attrs={k: v.to(device) for k, v in state["vertex_attrs"].items()},
        face_attrs={k: v.to(device) for k, v in state["face_attrs"].items()},
    )


def save_checkpoint(path: Path, state, config, guidances=()) -> None:
    """`guidances`: the run's distinct guidance objects; each one's `state_dict()` is saved."""
    payload = {
        "format": FORMAT_VERSION,
        "config": _plain(config.to_dict()),
        "iteration": state.iteration,
        "mesh": _mesh_state(state.mesh),
        "cage": _mesh_state(state.cage.mesh) if state.cage is not None else {},
        "field": state.field.state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "generator": state.generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "history": state.history.state_dict(),
        "guidance": [guidance.state_dict() for guidance in guidances],
    }
    # A second signal that stops the save leaves no partial file behind; the file has the
    # umask's mode, so a farm's other users can resume it.
    with temporary_path(path) as temp:
        torch.save(payload, temp)
        replace_file(temp, path)


def load_checkpoint(path: Path, state, config, guidances=()) -> None:
    """Fill `state` (built with the same config) and the guidance objects (the same ones, in
    the same order, as were saved) from `path`."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError) as exc:
        raise InputError(f"{path}: unreadable checkpoint ({exc})") from None
    if payload.get("format") != FORMAT_VERSION:
        raise InputError(f"{path}: checkpoint format {payload.get('format')} is not {FORMAT_VERSION}")
    if payload["config"] != _plain(config.to_dict()):
        raise InputError(f"{path}: checkpoint was written with different settings; rerun without --resume")
    device = state.mesh.device
    state.iteration = payload["iteration"]
    state.mesh = _mesh_from(payload["mesh"], device)
    if (state.cage is not None) != bool(payload["cage"]):
        raise InputError(f"{path}: checkpoint is of another kind of mesh (a subdivision cage or not); rerun without --resume")
    if state.cage is not None:
        state.cage.mesh = _mesh_from(payload["cage"], device)
    state.field.load_state_dict(payload["field"])
    state.optimizer.load_state_dict(payload["optimizer"])
    state.generator.set_state(payload["generator"])
    torch.set_rng_state(payload["torch_rng"])
    state.history.load_state_dict(payload["history"])
    saved = payload["guidance"]
    if len(saved) != len(guidances):
        raise InputError(f"{path}: checkpoint holds {len(saved)} guidance states, the run has {len(guidances)}")
    for guidance, guidance_state in zip(guidances, saved):
        guidance.load_state_dict(guidance_state)


def _plain(value):
    """Tuples become lists so a saved config compares equal to a fresh one."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


