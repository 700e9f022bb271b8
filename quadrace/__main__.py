"""``python -m quadrace``: the command line (``quadrace_cli.main``), the same as the ``quadrace`` console script.

An entry point, not part of the world layer: nothing imports it (tests/test_layers.py)."""

if __name__ == "__main__":
    from quadrace_cli.main import main

    main(prog_name="quadrace")
