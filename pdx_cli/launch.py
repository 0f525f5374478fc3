"""The ``pdx`` entry point: checks the GL back-end, then imports the commands and runs them."""

import sys


def main() -> None:
    """Run the pdx command line. A broken MuJoCo GL back-end (MUJOCO_GL) is one line and exit 2, checked
    before the commands are imported, since importing MuJoCo (via pytorch-kinematics) starts it."""
    from pipelines.sim.tasks import gl_backend_problem

    problem = gl_backend_problem()
    if problem is not None:
        sys.stderr.write(f"pdx: error: {problem}\n")
        sys.exit(2)
    from pdx_cli.evaluate import legacy_argv
    from pdx_cli.main import app

    args, note = legacy_argv(sys.argv[1:])
    if note is not None:
        sys.stderr.write(note + "\n")
    app(args=args, prog_name="pdx")
