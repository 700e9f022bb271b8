"""The learning layer's click commands (registered on the root group in ``cli.py``)."""
