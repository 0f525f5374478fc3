"""The dataset step (seed Sec. 4.1, App. A.3): ``request`` declares what to build, ``interaction`` is the
per-frame featuriser (interaction cloud, proximity, phase label) shared by ``build`` and the closed
loop, and ``build`` writes the ``dataset`` artifact (``pdx build-dataset``, ``pdx label``)."""
