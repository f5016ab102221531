# TUM RGB-D fr2_xyz (folder tum/fr2_xyz or tum/rgbd_dataset_freiburg2_xyz under the data root).
inherit_from: ../base.yaml
dataset:
  spec: tum/fr2_xyz
