"""Runtime safety layer: the GCBF monitor and the command limiter chain."""

MONITOR_BACKENDS = ("trace", "compile", "eager")  # here, so the config can check it without importing torch
