# The 2D phantom's ROI as a model alone (meshes/phantom2d_roi.vtu, mm; cut from phantom2d.vtu with the
# same node numbering).  For compliance_estimator and deformation_server; phantom_scanner needs the full
# model (phantom2d.yaml).  Clouds carry z = 0.  SI units.
/**:
  ros__parameters:
    frame_id: phantom_roi
    position_tolerance: 1.0e-6
    scene:
      mesh_file: phantom2d_roi.vtu
      mesh_scale: 0.001
      material_labels: [1]
      youngs_modulus: [10000.0]
      poisson_ratio: [0.49]
      roi_only: true
      fixed_sets: []                    # the ROI holds no fixed node
      interface_sets: [interface]       # bottom and side edges of the ROI
      plane: strain
      thickness: 0.01
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/phantom2d_compliance.json  # the same ROI as phantom2d.yaml: the same state
    boundary: cbc                       # or bottom / all_fix
    snap_distance: 0.01
