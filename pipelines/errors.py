"""The one exception type the library raises for bad input."""


class PdxError(Exception):
    """A problem with the user's input or environment, worded as one line.

    The message names the file (or option) and what is wrong with it; the CLI prints it
    as a single line on stderr and exits with status 2.
    """


def input_error(path: object, problem: str) -> PdxError:
    """Build a PdxError of the form ``<path>: <problem>``."""
    return PdxError(f"{path}: {problem}")
