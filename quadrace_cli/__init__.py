"""The command line's click commands (registered on the root group in ``quadrace_cli/main.py``): the top of the
layers, so a command may import the world (``quadrace``), learning (``acmpc``) and flight (``hil``)."""
