"""Geometry in metres and radians: frames and rotations, cameras and ray casting, meshes and boxes as
pure functions (arrays in, arrays out); the hand model (``hand_model``: URDF/MJCF kinematics, with the
state of a loaded robot) and region-level proximity (``proximity``, seed Sec. 4.2)."""
