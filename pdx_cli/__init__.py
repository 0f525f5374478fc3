"""pdx command-line interface: a thin typer shell over the ``pipelines`` library."""
