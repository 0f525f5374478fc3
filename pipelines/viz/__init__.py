"""What a person looks at: pictures and time lines of pdx's artifacts.

- :mod:`pipelines.viz.pictures`: ``pdx viz`` — a dataset frame's interaction cloud coloured by proximity
  (PNG and PLY) and an episode's proximity over time (PNG); the proximity colouring every viewer shares.
- :mod:`pipelines.viz.timeline`: ``pdx viz --rerun`` — datasets, offline evaluations and simulated
  evaluations as rerun recordings (time lines of clouds, meshes and series).
"""
