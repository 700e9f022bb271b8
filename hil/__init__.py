"""Flight: policy export and runtime, PX4 lockstep bridge, MAVLink offboard, mocap, safety envelope.

The flight layer: it imports the world (``quadrace``) and learning (``acmpc``: ``hil.export`` rebuilds an AC-MPC
export's MPC from ``acmpc.dynamics / solver / policy``; export_run alone uses the training stack); only
``quadrace_cli/`` (the command line) imports it (docs/architecture.md, tests/test_layers.py). Frames: our world is ENU /
body FLU, PX4 is NED / FRD; every conversion goes through ``hil.frames``.
"""
