# A slender body (meshes/slender.vtu, mm; issue 20): a 40 x 40 x 300 mm column, its foot (z = 0) fixed, the
# ROI its top 60 mm block.  The column bends easily, so a palpation moves the ROI almost rigidly.  One file
# for all three nodes.  SI units.
/**:
  ros__parameters:
    frame_id: slender_roi
    position_tolerance: 1.0e-6          # m
    scene:
      mesh_file: slender.vtu            # found in share/cbc_ros/meshes
      mesh_scale: 0.001                 # mm -> m
      material_labels: [1]
      youngs_modulus: [15000.0]
      poisson_ratio: [0.45]
      fixed_sets: [bottom]              # z = 0
      roi_field: roi                    # z in [240, 300] mm
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/slender_compliance.json
    boundary: cbc                       # or bottom (the ROI's bottom face, where the column attaches)
    snap_distance: 0.006
    # phantom_scanner: palpation at the centre of the ROI top, d0 = 0.3 % of 300 mm
    palpation_points: [0.02, 0.02, 0.30]
    palpation_grid: [3, 3]               # its 7 distinct directions, then the ring's 8 it lacks:
    palpation_directions: both           # sideways palpations pin the body's bending (docs/results.md)
    palpation_magnitude: 0.0009
    snr: 0.0
    seed: 0
