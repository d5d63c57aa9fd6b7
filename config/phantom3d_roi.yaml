# The 3D phantom's ROI as a model alone (meshes/phantom3d_roi.vtu, in metres: cut from the box that
# phantom3d.yaml builds in code, with the same node numbering).  For compliance_estimator and
# deformation_server; phantom_scanner needs the full model (phantom3d.yaml).  SI units.
/**:
  ros__parameters:
    frame_id: phantom_roi
    position_tolerance: 1.0e-6
    scene:
      mesh_file: phantom3d_roi.vtu
      mesh_scale: 1.0                   # the file is in metres
      material_labels: [1]
      youngs_modulus: [10000.0]
      poisson_ratio: [0.49]
      roi_only: true
      fixed_sets: []                    # the ROI holds no fixed node (the body's bottom is far below)
      interface_sets: [interface]       # bottom and side faces of the ROI
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/phantom3d_compliance.json  # the same ROI as phantom3d.yaml: the same state
    boundary: cbc                       # or bottom / all_fix
    snap_distance: 0.006
