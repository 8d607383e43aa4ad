"""The fixed-rate control loop, along its seams.

- :mod:`rigd.loop.tick`: :class:`ControlLoop`, the tick (wait, read, check, control, write,
  publish);
- :mod:`rigd.loop.transport`: the loop's channels in one object (status words, timing bins,
  events, texts, the command ring, sinks) and the status writer generated from the layout;
- :mod:`rigd.loop.handlers`: what each verb does to the loop, at a tick boundary;
- :mod:`rigd.loop.timing`: histograms and the overrun rules;
- :mod:`rigd.loop.safety`: what a sample says is a fault, which setpoints are allowed;
- :mod:`rigd.loop.trajectory`: move, sine and offline setpoints (on :mod:`rigd.profiles`);
- :mod:`rigd.loop.bump`: the switch-bump meter;
- :mod:`rigd.loop.commands`: the verbs' numeric arguments and the in-process request;
- :mod:`rigd.loop.codes`: the numbers the tick speaks in; :mod:`rigd.loop.messages` the words;
- :mod:`rigd.loop.shm`: the shared-memory layout between the core process and the supervisor;
- :mod:`rigd.loop.core`: the core process (``python -m rigd.loop.core``);
- :mod:`rigd.loop.spec`: what the core is given at spawn, and the one builder of each backend;
- :mod:`rigd.loop.params`: its config (overrun rules, move defaults, switch policy), which
  :mod:`rigd.config` loads.

This file imports nothing: the config loader reads :mod:`rigd.loop.params` without the tick.
"""
