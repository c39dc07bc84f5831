"""Loaded by the MAVProxy subprocess of the peer tests only (PYTHONPATH=tests/telemetry/peers).

MAVProxy's `gimbal` module imports its map code, whose window-layout helper does a bare
`import wx` even when no GUI is used; wxPython cannot be installed on this headless CI
machine. Give that one helper an empty placeholder so the module loads, *after* MAVProxy's
own wx detection has run (so it still knows it has no GUI), and take the placeholder away
again. Nothing MAVProxy does over MAVLink is touched.
"""

import sys
import types

try:
    from MAVProxy.modules.lib import mp_util  # noqa: F401  (detects "no wx" first)

    sys.modules["wx"] = types.ModuleType("wx")
    try:
        from MAVProxy.modules.lib import win_layout  # noqa: F401
    finally:
        del sys.modules["wx"]
except ImportError:
    pass
