"""math: the small, stage-free mathematics every stage reads the same way.

Owns rotations (quaternions, rotation matrices, TRIAD: `rotations`), small dense matrix
kernels written as loops for numba (`matrices`) and the compiled 3-vector value type
(`vec3`). Nothing here knows of vineyards, missions or Drake systems.

May import: numpy, numba and each other; nothing else of drake_gnc.
"""
