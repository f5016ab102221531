# Any Replica scene as preprocessed by NICE-SLAM (replica/<scene> or Replica/<scene> under the data
# root: results/frame*.jpg, results/depth*.png / 6553.5, traj.txt). The camera below is NICE-SLAM's
# for every Replica scene; it is set explicitly so a run does not depend on finding cam_params.json
# (which the loader otherwise reads from the scene folder or one level up).
inherit_from: ../base.yaml
dataset:
  spec: replica/room0
  options:
    intrinsics: {fx: 600.0, fy: 600.0, cx: 599.5, cy: 339.5, width: 1200, height: 680}
    depth_scale: 6553.5
