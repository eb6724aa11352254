"""The test and replay harness: simulated ECU, in-process closed loop, case runs, multi-process HIL drive, demo."""
