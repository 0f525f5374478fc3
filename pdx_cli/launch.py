"""The ``pdx`` entry point: tunes the allocator, checks the GL back-end, then imports the command it is given
and runs it."""

import sys


def main() -> None:
    """Run the pdx command line. A broken MuJoCo GL back-end (MUJOCO_GL) is one line and exit 2, checked
    before the commands are imported, since importing MuJoCo starts it."""
    from pipelines.allocator import keep_freed_memory
    from pipelines.sim.tasks import gl_backend_problem

    keep_freed_memory()  # training and evaluation steps reuse warm pages (pipelines/allocator.py)

    problem = gl_backend_problem()
    if problem is not None:
        sys.stderr.write(f"pdx: error: {problem}\n")
        sys.exit(2)
    from pdx_cli.main import command_of, make_app

    args, name = sys.argv[1:], command_of(sys.argv[1:])
    if name == "eval":
        from pdx_cli.evaluate import legacy_argv

        args, note = legacy_argv(args)
        if note is not None:
            sys.stderr.write(note + "\n")
    # only the named command's module is imported (all of them for --help or a mistyped command)
    make_app(None if name is None else [name])(args=args, prog_name="pdx")
