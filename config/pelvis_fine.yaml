# The SYNTHETIC male pelvis at about 3x the nodes of pelvis.yaml (meshes/pelvis_fine.vtu, mm; same anatomy,
# labels, node sets and ROI from the perineal skin to the prostate).  For resolution studies.
# One file for all three nodes; each reads the parameters it declares.  SI units.
/**:
  ros__parameters:
    frame_id: pelvis_roi
    position_tolerance: 1.0e-6          # m
    scene:
      mesh_file: pelvis_fine.vtu        # found in share/cbc_ros/meshes
      mesh_scale: 0.001                 # mm -> m
      material_labels: [1, 2, 3]        # soft tissue, prostate, bladder
      youngs_modulus: [15000.0, 20000.0, 10000.0]
      poisson_ratio: [0.49, 0.49, 0.49]
      fixed_sets: [bone]
      roi_field: roi
    # compliance_estimator
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/pelvis_fine_compliance.json
    # deformation_server: cbc, or the conventional baselines only_bone / all (free_set stays free)
    boundary: cbc
    free_set: skin
    snap_distance: 0.006
    # phantom_scanner: palpation at the perineal skin below the prostate, d0 = 0.3 % of 137 mm
    palpation_points: [0.0655, 0.085, 0.0]
    palpation_grid: [2, 2]
    palpation_magnitude: 0.000411
    snr: 0.0
    seed: 0
