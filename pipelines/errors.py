"""The one exception type the library raises for bad input."""


class PdxError(Exception):
    """A problem with the user's input or environment, worded as one line.

    The message names the file (or option) and what is wrong with it; the CLI prints it
    as a single line on stderr and exits with status 2.
    """


def input_error(path: object, problem: str) -> PdxError:
    """Build a PdxError of the form ``<path>: <problem>``."""
    return PdxError(f"{path}: {problem}")


class StaleArtifact(PdxError):
    """The output path holds an artifact of the same kind from other inputs, parameters or code.

    Raised before the step does any work; ``pdx run`` catches it and reruns the step with ``force``."""

    def __init__(self, path: object, reason: str) -> None:
        super().__init__(f"{path}: output exists and is stale ({reason}); use --force to replace it")
        self.path, self.reason = path, reason

    def __reduce__(self) -> tuple[type, tuple[object, str]]:  # raised in a worker process, re-raised here
        return (StaleArtifact, (self.path, self.reason))
