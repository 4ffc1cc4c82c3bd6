"""Geometry kernels every stage and ``fite.viz`` share: the floor above ``fite._util``.

``sampling`` (area-uniform surface samples), ``occupancy`` (generalized winding numbers), ``mesh``
(edges, components, submeshes, face and vertex normals), ``knn`` (KD-tree nearest neighbours),
``raster`` (numba z-buffer rasteriser and point splats) and ``poisson`` (screened Poisson meshes).
Nothing is re-exported here, so importing one kernel does not load the others' dependencies; the
modules import only third-party libraries, ``fite._util`` and ``fite.errors``.
"""
