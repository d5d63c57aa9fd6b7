# An ROI on a stalk (meshes/stalk.vtu, mm; issue 20): a 60 mm cube (E 15 kPa) on a soft 20 x 20 x 100 mm
# stalk (E 5 kPa) whose foot (z = 0) is fixed; the ROI is the cube.  The stalk bends and twists easily, so a
# palpation moves the ROI almost rigidly.  One file for all three nodes.  SI units.
/**:
  ros__parameters:
    frame_id: stalk_roi
    position_tolerance: 1.0e-6          # m
    scene:
      mesh_file: stalk.vtu              # found in share/cbc_ros/meshes
      mesh_scale: 0.001                 # mm -> m
      material_labels: [1, 2]           # block, stalk
      youngs_modulus: [15000.0, 5000.0]
      poisson_ratio: [0.45, 0.45]
      fixed_sets: [bottom]              # z = 0, the stalk's foot
      roi_field: roi                    # the cube, z in [100, 160] mm
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/stalk_compliance.json
    boundary: cbc                       # or bottom (the 20 x 20 mm face where the stalk attaches)
    snap_distance: 0.006
    # phantom_scanner: palpation at the centre of the ROI top, d0 = 0.3 % of 160 mm
    palpation_points: [0.03, 0.03, 0.16]
    palpation_grid: [3, 3]               # its 7 distinct directions, then the ring's 8 it lacks:
    palpation_directions: both           # sideways palpations pin the body's bending (docs/results.md)
    palpation_magnitude: 0.00048
    snr: 0.0
    seed: 0
