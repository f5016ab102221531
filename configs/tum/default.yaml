# Any TUM RGB-D sequence (tum/<scene>, e.g. tum/fr1_room). The camera (fr1/fr2/fr3) comes from the
# folder name; set dataset.options.camera or dataset.options.intrinsics for other names. rgb <-> depth
# and frame <-> ground-truth are associated within the loader's 0.02 s (max_dt, max_pose_dt).
inherit_from: ../base.yaml
dataset:
  spec: tum/fr1_desk
