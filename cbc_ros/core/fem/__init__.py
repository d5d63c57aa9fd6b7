"""The finite-element model: linear simplex meshes, their files, node sets, materials and assembly.

- :mod:`.mesh`: :class:`~.mesh.Mesh`, validation, rigid-body modes, structured box meshes
- :mod:`.mesh_io`: reading mesh files with meshio (:func:`~.mesh_io.load_mesh`), facet and point-data sets
- :mod:`.node_sets`: node sets from configuration selectors
- :mod:`.locate`: point location and barycentric weights
- :mod:`.materials`, :mod:`.assembly`: linear-elastic materials, stiffness and load assembly
- :mod:`.submodel`: cutting a sub-mesh (the ROI) out of a mesh

The lowest layer: imports numpy, scipy and meshio only, nothing else of :mod:`cbc_ros`.
"""
