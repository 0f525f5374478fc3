"""``pdx stream`` (seed Sec. 4.1, App. A.1: teleoperation with proximity feedback): ``sources`` read joint states
and object poses (an MCAP replay, live ZeroMQ), ``live`` turns each joint state into a frame with the
featuriser of ``build-dataset``, ``publish`` sends the frames out on ZeroMQ, ``viewer`` shows them in a
browser (viser), ``session`` runs the loop; ``messages`` holds the wire formats, ``headless`` a Chromium that
watches the viewer (tests, benchmark, screenshots)."""
