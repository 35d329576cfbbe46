"""A stand-in for the parts of usdview a plug-in touches (usdview is not pip-installable).

It mirrors the contract of pxr.Usdviewq.plugin (PluginContainer with deferredImport, a
registry whose command plugins call back with the UsdviewApi, a UI builder with menus) and
of UsdviewApi (`stage`, `qMainWindow`, `PrintStatus`, `UpdateGUI`), plus the two Qt dialogs
the MagicClay commands open. `load_plugins` discovers containers through libplug as usdview
does: register plugInfo.json, find types derived from PluginContainer, load their plug-in.
"""

from __future__ import annotations

import importlib
import sys
import types
from dataclasses import dataclass, field

from pxr import Plug, Tf

PLUGIN_MODULE = "pxr.Usdviewq.plugin"
_installed: dict[str, types.ModuleType] = {}


class CommandPlugin:
    def __init__(self, name, display_name, callback, description, usdview_api):
        self.name, self.displayName, self.description = name, display_name, description
        self._callback, self._api = callback, usdview_api

    def run(self):
        self._callback(self._api)


class PluginRegistry:
    def __init__(self, usdview_api):
        self._api = usdview_api
        self.commands: dict[str, CommandPlugin] = {}

    def registerCommandPlugin(self, name, displayName, callback, description=""):
        if name in self.commands:
            raise ValueError(f"duplicate command plugin {name}")
        self.commands[name] = CommandPlugin(name, displayName, callback, description, self._api)
        return self.commands[name]


class PluginMenu:
    SEPARATOR = "---"

    def __init__(self):
        self.items: list = []

    def addItem(self, commandPlugin, shortcut=None):
        self.items.append(commandPlugin)

    def addSeparator(self):
        self.items.append(self.SEPARATOR)

    def item(self, display_name: str) -> CommandPlugin:
        return next(i for i in self.items if i != self.SEPARATOR and i.displayName == display_name)


class PluginUIBuilder:
    def __init__(self):
        self.menus: dict[str, PluginMenu] = {}

    def findOrCreateMenu(self, menuName):
        return self.menus.setdefault(menuName, PluginMenu())


class PluginContainer:
    """Same contract as usdview's: subclasses implement registerPlugins and configureView."""

    def deferredImport(self, moduleName):
        return _Deferred(moduleName, self.__module__)

    def registerPlugins(self, plugRegistry, plugCtx):
        raise NotImplementedError

    def configureView(self, plugRegistry, plugUIBuilder):
        raise NotImplementedError


PluginContainer.__module__ = PLUGIN_MODULE  # the Tf type name plugInfo.json files name as their base


class _Deferred:
    """Attributes are callables that import the module on first call (as usdview's DeferredImport)."""

    def __init__(self, module_name, package):
        self._module_name, self._package = module_name, package

    def __getattr__(self, attr):
        def call(*args, **kwargs):
            module = importlib.import_module(self._module_name, package=self._package)
            return getattr(module, attr)(*args, **kwargs)

        return call


@dataclass
class Dialogs:
    """Records what the plug-in shows and answers its questions from a script."""

    shown: list[tuple[str, str]] = field(default_factory=list)
    asked: list[list[str]] = field(default_factory=list)
    answers: list[int | None] = field(default_factory=list)  # index to pick, None to cancel


DIALOGS = Dialogs()


class QMessageBox:
    @staticmethod
    def information(parent, title, text):
        assert parent is not None, "dialogs must be parented to usdview's main window"
        DIALOGS.shown.append((title, text))


class QInputDialog:
    @staticmethod
    def getItem(parent, title, label, items, current=0, editable=True):
        assert parent is not None, "dialogs must be parented to usdview's main window"
        DIALOGS.asked.append(list(items))
        pick = DIALOGS.answers.pop(0)
        return (items[pick], True) if pick is not None else ("", False)


class UsdviewApi:
    def __init__(self, stage):
        self.stage = stage
        self.qMainWindow = object()
        self.statuses: list[str] = []
        self.gui_updates = 0

    def PrintStatus(self, msg):
        self.statuses.append(msg)

    def UpdateGUI(self):
        self.gui_updates += 1


def install() -> None:
    """Put pxr.Usdviewq, .plugin and .qt into sys.modules (once: Tf types cannot be redefined)."""
    if not _installed:
        package = types.ModuleType("pxr.Usdviewq")
        package.__path__ = []
        plugin = types.ModuleType(PLUGIN_MODULE)
        plugin.PluginContainer = PluginContainer
        plugin.PluginContainerTfType = Tf.Type.Define(PluginContainer)
        qt = types.ModuleType("pxr.Usdviewq.qt")
        qt.QtWidgets = types.SimpleNamespace(QMessageBox=QMessageBox, QInputDialog=QInputDialog)
        _installed.update({"pxr.Usdviewq": package, PLUGIN_MODULE: plugin, "pxr.Usdviewq.qt": qt})
    sys.modules.update(_installed)


def load_plugins(plugin_dir, usdview_api) -> tuple[PluginRegistry, PluginUIBuilder]:
    """What usdview does at start-up, for the plug-ins whose plugInfo.json is in `plugin_dir`."""
    Plug.Registry().RegisterPlugins(str(plugin_dir))
    base = _installed[PLUGIN_MODULE].PluginContainerTfType
    registry, builder = PluginRegistry(usdview_api), PluginUIBuilder()
    containers = []
    for container_type in Plug.Registry.GetAllDerivedTypes(base):
        Plug.Registry().GetPluginForType(container_type).Load()
        assert container_type.pythonClass is not None, f"{container_type.typeName}: not defined by its module"
        containers.append(container_type.pythonClass())
    for container in containers:
        container.registerPlugins(registry, usdview_api)
    for container in containers:
        container.configureView(registry, builder)
    return registry, builder
