"""The ``edgeq`` command line: thin typer commands over the library."""
