# The paper's 3D phantom at h = 5 mm: the body, ROI box and palpation of phantom3d.yaml on a
# 28 x 28 x 32 box (27 753 nodes; ROI 13 x 13 x 17 = 2873 nodes).  For resolution studies: the full
# model has 83 k DOF (the scanner factorises it at start-up).  One file for all three nodes.  SI units.
/**:
  ros__parameters:
    frame_id: phantom_roi
    position_tolerance: 1.0e-6
    scene:
      mesh_file: ""                     # structured box from box_lengths / box_divisions
      box_lengths: [0.14, 0.14, 0.16]
      box_divisions: [28, 28, 32]
      material_labels: [1]
      youngs_modulus: [10000.0]
      poisson_ratio: [0.49]
      fixed_sets: [min2]                # z = 0
      roi_box: [0.04, 0.04, 0.08, 0.10, 0.10, 0.16]
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/phantom3d_fine_compliance.json
    boundary: cbc                       # or bottom / all_fix
    snap_distance: 0.006
    palpation_points: [0.07, 0.07, 0.16]
    palpation_grid: [2, 2]
    palpation_magnitude: 0.00048        # 0.3 % of 160 mm
    snr: 0.0
    seed: 0
