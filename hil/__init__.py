"""Flight: policy export and runtime, PX4 lockstep bridge, MAVLink offboard, mocap, safety envelope.

Imports flow ``cli -> hil -> quadrace`` (and ``hil.export -> acmpc.dynamics / solver / policy`` to rebuild an
AC-MPC export's MPC; export_run alone uses the training stack); nothing here is imported by ``quadrace`` or
``acmpc``. Frames: our world is ENU / body FLU, PX4 is NED / FRD; every conversion goes through ``hil.frames``.
"""
