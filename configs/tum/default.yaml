# Any TUM RGB-D sequence (tum/<scene>, e.g. tum/fr1_room). The camera (fr1/fr2/fr3) comes from the
# folder name; set dataset.options.camera or dataset.options.intrinsics for other names.
inherit_from: ../base.yaml
dataset:
  spec: tum/fr1_desk
  options:
    max_dt: 0.02       # rgb <-> depth association bound (s)
    max_pose_dt: 0.02  # frame <-> ground-truth bound (s); frames without a pose are dropped
