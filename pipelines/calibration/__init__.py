"""Metric-scale calibration of a reconstructed object mesh from RGB-D views (seed App. A.2).

``method`` calibrates, ``step`` is the ``calibrate`` step, ``calibrated_object`` reads and writes its
artifact (light: readers of the artifact need neither open3d nor trimesh)."""
