"""The daemon: the supervisor, the control socket's server and verbs, the port to the core,
the recorder, logging, metrics."""
