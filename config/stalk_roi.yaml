# The stalk body's ROI (the cube) as a model alone (meshes/stalk_roi.vtu, mm; cut from stalk.vtu with the
# same node numbering).  For compliance_estimator and deformation_server; phantom_scanner needs the full
# model (stalk.yaml).  SI units.
/**:
  ros__parameters:
    frame_id: stalk_roi
    position_tolerance: 1.0e-6          # m
    scene:
      mesh_file: stalk_roi.vtu          # found in share/cbc_ros/meshes
      mesh_scale: 0.001                 # mm -> m
      material_labels: [1]              # the block (the stalk lies outside the ROI)
      youngs_modulus: [15000.0]
      poisson_ratio: [0.45]
      roi_only: true                    # the mesh is the ROI
      fixed_sets: []                    # the ROI holds no fixed node (the stalk's foot is 100 mm below)
      interface_sets: [interface]       # the 20 x 20 mm patch of the bottom face where the stalk attaches
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/stalk_compliance.json     # the same ROI as stalk.yaml: the same state
    boundary: cbc                       # or bottom
    snap_distance: 0.006
