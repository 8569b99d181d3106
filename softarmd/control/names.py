"""The controllers a user can select, and the compiled law each one runs: the one list the
config file, the wire, the recording's controller codes, the CLIs and Table II derive from.

No imports: the wire's command parser and the recording layout read it without CasADi.
"""

from __future__ import annotations

# Order matters: a controller's code in the recording and the status block is its index + 1
# (0: none), so new controllers are appended.
CONTROLLER_LAWS = {"AC": "ac_task", "ID": "id_task", "PID": "static_pid"}
CONTROLLERS = tuple(CONTROLLER_LAWS)
CONTROLLER_CODES = {"none": 0, **{name: i + 1 for i, name in enumerate(CONTROLLERS)}}
