# TUM RGB-D fr1_desk (folder tum/fr1_desk or tum/rgbd_dataset_freiburg1_desk under the data root).
inherit_from: ../base.yaml
dataset:
  spec: tum/fr1_desk
