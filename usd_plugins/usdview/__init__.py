"""usdview plug-in: a MagicClay menu to read, mute and inspect the edit history of the open stage.

usdview finds it through `plugInfo.json` in this folder (on PXR_PLUGINPATH_NAME) and imports
this module by name (so the repository root, or an installed magicclay-usd, must be on
PYTHONPATH); see docs/usdview.md. The commands live in `.commands`, imported on first use, so
a usdview start costs nothing until the menu is used.
"""

from pxr import Tf
from pxr.Usdviewq.plugin import PluginContainer

MENU = "MagicClay"
# (command name, menu text, function in .commands, tooltip); None is a separator.
MENU_ITEMS = (
    ("showHistory", "Show History", "show_history", "List this stage's MagicClay edits, strongest first"),
    None,
    ("muteStrongest", "Mute Strongest Edit", "mute_strongest", "Preview undoing the strongest active edit (session only)"),
    ("unmuteNext", "Unmute Next Edit", "unmute_next", "Bring back the most recently muted edit"),
    ("toggleEdit", "Mute/Unmute Edit...", "toggle_edit", "Choose an edit and flip whether it is muted"),
    None,
    ("openReport", "Open Edit Report...", "open_report", "Show an edit's JSON report, or its provenance"),
)


class MagicClayPluginContainer(PluginContainer):
    """Registers the MagicClay commands and puts them in a MagicClay menu."""

    def registerPlugins(self, plugRegistry, usdviewApi):
        commands = self.deferredImport(".commands")
        self._items = [
            None if item is None else plugRegistry.registerCommandPlugin(
                f"{type(self).__name__}.{item[0]}", item[1], getattr(commands, item[2]), item[3]
            )
            for item in MENU_ITEMS
        ]

    def configureView(self, plugRegistry, plugUIBuilder):
        menu = plugUIBuilder.findOrCreateMenu(MENU)
        for command in self._items:
            if command is None:
                menu.addSeparator()
            else:
                menu.addItem(command)


Tf.Type.Define(MagicClayPluginContainer)
