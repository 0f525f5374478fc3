"""Pure geometry: cameras, point clouds, rotations, bounding boxes (arrays in, arrays out)."""
