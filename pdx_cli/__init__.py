"""pdx command-line interface: a thin typer shell over the ``pipelines`` library. The entry point is
:func:`pdx_cli.launch.main`; importing this package has no side effects."""
