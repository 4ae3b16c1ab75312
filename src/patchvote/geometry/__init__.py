"""Geometry core: SE(3), rotations, camera model, sampling and neighbourhoods, PCA local frames,
meshes. Millimetres; transforms ``T_a2b`` are 4x4 float64."""
