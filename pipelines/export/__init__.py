"""Exports of a ``dataset`` artifact for the field's other tools (``pdx export``): DP3's zarr, LeRobotDataset v3.0."""
