# The SYNTHETIC pelvis' ROI as a patient model alone (meshes/pelvis_roi.vtu, mm): what real use has, no
# full model.  For compliance_estimator and deformation_server; phantom_scanner, the simulation's stand-in
# for imaging, needs the full model (pelvis.yaml).  The file is cut from pelvis.vtu with the same node
# numbering, so both files give the nodes the same ROI, interface, estimate and answers.  SI units.
/**:
  ros__parameters:
    frame_id: pelvis_roi
    position_tolerance: 1.0e-6          # m
    scene:
      mesh_file: pelvis_roi.vtu         # found in share/cbc_ros/meshes
      mesh_scale: 0.001                 # mm -> m
      material_labels: [1, 2]           # soft tissue, prostate (the bladder lies outside the ROI)
      youngs_modulus: [15000.0, 20000.0]
      poisson_ratio: [0.49, 0.49]
      roi_only: true                    # the mesh is the ROI
      fixed_sets: [bone]                # held: the ROI's bone nodes (pubic arch)
      interface_sets: [interface]       # where the rest of the body attaches
    # compliance_estimator
    estimator: output_error
    model: padding                      # coupled padding moduli (output_error only); or diag / block
    state_file: $ROS_HOME/cbc_ros/pelvis_compliance.json    # the same ROI as pelvis.yaml: the same state
    # deformation_server: cbc, or the conventional baselines only_bone / all (free_set stays free)
    boundary: cbc
    free_set: skin
    snap_distance: 0.006
