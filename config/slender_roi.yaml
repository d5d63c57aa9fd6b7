# The slender body's ROI as a model alone (meshes/slender_roi.vtu, mm; cut from slender.vtu with the same
# node numbering).  For compliance_estimator and deformation_server; phantom_scanner needs the full model
# (slender.yaml).  SI units.
/**:
  ros__parameters:
    frame_id: slender_roi
    position_tolerance: 1.0e-6          # m
    scene:
      mesh_file: slender_roi.vtu        # found in share/cbc_ros/meshes
      mesh_scale: 0.001                 # mm -> m
      material_labels: [1]
      youngs_modulus: [15000.0]
      poisson_ratio: [0.45]
      roi_only: true                    # the mesh is the ROI
      fixed_sets: []                    # the ROI holds no fixed node (the column's foot is 240 mm below)
      interface_sets: [interface]       # the ROI's bottom face, where the column attaches
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/slender_compliance.json   # the same ROI as slender.yaml: the same state
    boundary: cbc                       # or bottom
    snap_distance: 0.006
