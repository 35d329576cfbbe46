"""The MagicClay menu commands. Each takes usdview's UsdviewApi and is a thin shell over
magicclay.usd.history: the history is the root layer's edit sublayers, strongest first, and
muting is `Usd.Stage.MuteLayer` (what usdview's Layer Stack does), so nothing is saved to disk.
"""

from __future__ import annotations

import json
from pathlib import Path

from pxr.Usdviewq.qt import QtWidgets

from magicclay.usd.history import EditRecord, list_edits, mute_edit

TITLE = "MagicClay"
NO_EDITS = "No MagicClay edits in this stage's root layer."
REPORT_SUFFIX = ".json"
JSON_INDENT = 2


def stage_edits(usdviewApi) -> list[EditRecord]:
    """The open stage's edits, strongest first, each marked muted as the stage has it now."""
    stage = usdviewApi.stage
    return list_edits(stage.GetRootLayer(), muted=set(stage.GetMutedLayers()))


def describe(record: EditRecord) -> str:
    """One line per edit: number, id, guidance and what drove it, seed, and whether it is muted."""
    info = record.provenance
    driver = info.get("prompt") or info.get("reference") or ""
    state = "  [muted]" if record.muted else ""
    return f"#{record.number} {record.edit_id}  {info.get('guidance', '?')} {driver!r} seed {info.get('seed', '-')}{state}"


def show_history(usdviewApi) -> None:
    records = stage_edits(usdviewApi)
    text = "\n".join(describe(r) for r in records) if records else NO_EDITS
    _show(usdviewApi, f"{TITLE}: history (strongest first)", text)


def mute_strongest(usdviewApi) -> None:
    """Mute the strongest edit still active: repeated use steps back through the history."""
    active = [r for r in stage_edits(usdviewApi) if not r.muted]
    if not active:
        _status(usdviewApi, "no active MagicClay edit to mute")
        return
    _set_muted(usdviewApi, active[0], True)


def unmute_next(usdviewApi) -> None:
    """Unmute the weakest muted edit: the inverse step of `mute_strongest`."""
    muted = [r for r in stage_edits(usdviewApi) if r.muted]
    if not muted:
        _status(usdviewApi, "no muted MagicClay edit")
        return
    _set_muted(usdviewApi, muted[-1], False)


def toggle_edit(usdviewApi) -> None:
    record = _choose(usdviewApi, "Mute or unmute which edit?")
    if record is not None:
        _set_muted(usdviewApi, record, not record.muted)


def open_report(usdviewApi) -> None:
    """Show `<edit-id>.json` beside the edit's layer if it exists, else the provenance in the layer."""
    record = _choose(usdviewApi, "Show the report of which edit?")
    if record is None:
        return
    report = report_path(record)
    if report.is_file():
        text = report.read_text()
    else:
        text = f"No report at {report}; provenance stored in the layer:\n" + json.dumps(record.to_json(), indent=JSON_INDENT, sort_keys=True)
    _show(usdviewApi, f"{TITLE}: {record.edit_id}", text)


def report_path(record: EditRecord) -> Path:
    return Path(record.layer_path).with_suffix(REPORT_SUFFIX)


def _set_muted(usdviewApi, record: EditRecord, muted: bool) -> None:
    mute_edit(usdviewApi.stage, record, muted)
    usdviewApi.UpdateGUI()
    _status(usdviewApi, f"{'muted' if muted else 'unmuted'} {record.edit_id} (this session only; `magicclay-usd revert` makes it permanent)")


def _choose(usdviewApi, question: str) -> EditRecord | None:
    records = stage_edits(usdviewApi)
    if not records:
        _show(usdviewApi, TITLE, NO_EDITS)
        return None
    labels = [describe(r) for r in records]
    label, accepted = QtWidgets.QInputDialog.getItem(usdviewApi.qMainWindow, TITLE, question, labels, 0, False)
    return records[labels.index(label)] if accepted and label in labels else None


def _show(usdviewApi, title: str, text: str) -> None:
    print(f"{title}\n{text}")  # a copy for usdview's terminal and interpreter, and for copy-paste
    QtWidgets.QMessageBox.information(usdviewApi.qMainWindow, title, text)


def _status(usdviewApi, message: str) -> None:
    print(f"{TITLE}: {message}")
    usdviewApi.PrintStatus(f"{TITLE}: {message}")
