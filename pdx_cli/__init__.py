"""pdx command-line interface: a thin typer shell over the ``pipelines`` library."""

import sys

from pipelines.sim.tasks import gl_backend_problem

_GL_PROBLEM = gl_backend_problem()  # checked before any import of MuJoCo (via pytorch-kinematics) can fail
if _GL_PROBLEM is not None:
    sys.stderr.write(f"pdx: error: {_GL_PROBLEM}\n")
    sys.exit(2)
