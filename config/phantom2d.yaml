# The paper's 2D phantom (meshes/phantom2d.vtu, mm): 140 x 160 mm, 10 mm thick, plane strain, bottom
# fixed, ROI the 60 x 80 mm top centre.  Clouds carry z = 0.  One file for all three nodes.  SI units.
/**:
  ros__parameters:
    frame_id: phantom_roi
    position_tolerance: 1.0e-6
    scene:
      mesh_file: phantom2d.vtu
      mesh_scale: 0.001
      material_labels: [1]
      youngs_modulus: [10000.0]
      poisson_ratio: [0.49]
      fixed_sets: [bottom]
      roi_field: roi
      plane: strain
      thickness: 0.01
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/phantom2d_compliance.json
    boundary: cbc                       # or bottom / all_fix
    snap_distance: 0.01
    palpation_points: [0.07, 0.16]
    palpation_grid: [4]
    palpation_magnitude: 0.00048
    snr: 0.0
    seed: 0
