"""USD boundary: reading stages, selections, writing edit layers, history, baking, validation.

Importing this package registers the codeless MagicClayEditAPI schema. pxr reads
PXR_PLUGINPATH_NAME when its plug registry first loads, so the variable is set before the first
pxr import; if pxr was already imported, the plug-in is registered explicitly instead.
"""

import os
import sys

from usd_plugins import SCHEMA_DIR

_PLUGIN_PATH_VAR = "PXR_PLUGINPATH_NAME"
_pxr_loaded = "pxr.Plug" in sys.modules
if str(SCHEMA_DIR) not in os.environ.get(_PLUGIN_PATH_VAR, "").split(os.pathsep):
    os.environ[_PLUGIN_PATH_VAR] = os.pathsep.join(filter(None, [str(SCHEMA_DIR), os.environ.get(_PLUGIN_PATH_VAR)]))

from pxr import Plug, Tf  # noqa: E402  (must follow the environment change above)

if _pxr_loaded and Tf.Type.FindByName("MagicClaySchemaMagicClayEditAPI").isUnknown:
    Plug.Registry().RegisterPlugins(str(SCHEMA_DIR))
