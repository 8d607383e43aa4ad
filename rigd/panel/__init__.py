"""``rigd panel``: a live web front panel for the running daemon, in a process of its own.

A client of the control socket like the CLI (it imports :mod:`rigd.client` and
:mod:`rigd.protocol` only, the import contracts hold it so): the scope from the ``stream`` verb,
the state from ``status``, every command through the daemon's own verbs. Needs the ``panel``
extra (starlette, uvicorn). docs/panel.md.
"""
