"""hybridforce: force estimation from OCT volumes.

Classical, interpretable pipelines (3D optical flow, surface registration, physics
descriptors, linear / Gaussian-process / Kalman estimators) side by side with the
Siamese 3D CNNs of Gessert et al. (IJCARS 2018), on the same data, under the same metrics.

Conventions (see README): volumes are ``(Z, Y, X)`` arrays with Z the axial direction
growing into the tissue, intensities log-compressed in [0, 1]; spacing ``(dz, dy, dx)`` in
mm per voxel; forces in newtons, ``(Fx, Fy, Fz)`` exerted by the tool on the tissue
(pressing in gives ``Fz > 0``); displacement fields ``(3, Z, Y, X)`` ordered
``(uz, uy, ux)`` in voxels with ``reference(p) ≈ deformed(p + u(p))``.
"""

__version__ = "0.1.0"
